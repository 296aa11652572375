#version 430
// Shadow-map pass: the deformed mesh seen from the plate camera.
#include "mesh_common.glsl"
#include "pose.glsl"
uniform mat4 camera_from_world;
out float view_depth;
void main() {
    uint tri = uint(gl_VertexID) / 3u;
    uint corner = uint(gl_VertexID) % 3u;
    vec3 p = vertex_position(corner_vertex(tri, corner));
    view_depth = -(camera_from_world * vec4(p, 1.0)).z;
    gl_Position = pose_mat4(POSE_CLIP) * vec4(p, 1.0);
}
