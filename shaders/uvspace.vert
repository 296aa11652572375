#version 430
// UV pass: every triangle is drawn at its texture coordinates (glTF layout: row 0 is v = 0).
#include "mesh_common.glsl"
out vec3 world_pos;
out vec3 bary;
flat out vec3 face_normal;
flat out uint tri_id;
void main() {
    uint tri = uint(gl_VertexID) / 3u;
    uint corner = uint(gl_VertexID) % 3u;
    vec3 p0 = vertex_position(corner_vertex(tri, 0u));
    vec3 p1 = vertex_position(corner_vertex(tri, 1u));
    vec3 p2 = vertex_position(corner_vertex(tri, 2u));
    face_normal = cross(p1 - p0, p2 - p0);
    uint v = corner_vertex(tri, corner);
    world_pos = vertex_position(v);
    bary = vec3(corner == 0u, corner == 1u, corner == 2u);
    tri_id = tri;
    vec2 uv = vertex_uv(v);
    gl_Position = vec4(uv * 2.0 - 1.0, 0.0, 1.0);
}
