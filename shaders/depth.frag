#version 430
// Linear camera depth (metres along the view axis) of the nearest surface.
in float view_depth;
layout(location = 0) out float depth_out;
void main() { depth_out = view_depth; }
