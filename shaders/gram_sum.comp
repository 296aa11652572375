#version 430
// Adds gram.comp's per-workgroup partial sums (compensated summation), so only one Gram matrix per
// reference is read back.
layout(local_size_x = 64) in;

layout(std430, binding = 7) readonly buffer Partials { float partials[]; };  // [group][value]
layout(std430, binding = 8) writeonly buffer Total { float total[]; };

uniform uint n_values;  // values per group
uniform uint n_groups;

void main() {
    uint v = gl_GlobalInvocationID.x;
    if (v >= n_values) return;
    precise float sum = 0.0, carry = 0.0;  // precise: keep the compensation from being optimised away
    for (uint g = 0u; g < n_groups; ++g) {
        precise float y = partials[g * n_values + v] - carry;
        precise float s = sum + y;
        carry = (s - sum) - y;
        sum = s;
    }
    total[v] = sum;
}
