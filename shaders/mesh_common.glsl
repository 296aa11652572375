// Vertex pulling shared by the Primitex passes: positions, UVs and triangle indices live in SSBOs
// so a draw of 3*F vertices needs no vertex arrays and the deformed positions upload once per frame.
layout(std430, binding = 0) readonly buffer Positions { float positions[]; };
layout(std430, binding = 1) readonly buffer UVs { float uvs[]; };
layout(std430, binding = 2) readonly buffer Indices { uint indices[]; };

vec3 vertex_position(uint v) { return vec3(positions[3u * v], positions[3u * v + 1u], positions[3u * v + 2u]); }
vec2 vertex_uv(uint v) { return vec2(uvs[2u * v], uvs[2u * v + 1u]); }
uint corner_vertex(uint tri, uint corner) { return indices[3u * tri + corner]; }
