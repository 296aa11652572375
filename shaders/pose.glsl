// The rig's pose for one solver step, in one buffer (binding 12) that the host writes (solve steps on the
// host) or lm.comp writes (steps solved on the GPU): the shadow pass's clip matrix, the rigid motion for
// deform.comp and gram.comp, the rigid columns' derivatives and the target weights. Offsets in floats
// (gl/pose.py has the same numbers).
#define POSE_CLIP 0u       // mat4 clip_from_world, column-major
#define POSE_ROT 16u       // mat3 world from rest, column-major
#define POSE_TRANS 25u     // vec3: X = rot (B - pivot) + pivot + trans
#define POSE_ORIGIN 28u    // vec3 pivot + trans
#define POSE_RIGID_Q 32u   // 8 x mat3: dX_rest/dtheta = rigid_q (X_rest - pivot) + rigid_v, column-major
#define POSE_RIGID_V 104u  // 8 x vec3
#define POSE_WEIGHTS 128u  // the target weights

#ifdef POSE_WRITER
layout(std430, binding = 12) buffer Pose { float pose[]; };
#else
layout(std430, binding = 12) readonly buffer Pose { float pose[]; };
#endif

vec3 pose_vec3(uint o) { return vec3(pose[o], pose[o + 1u], pose[o + 2u]); }
mat3 pose_mat3(uint o) { return mat3(pose_vec3(o), pose_vec3(o + 3u), pose_vec3(o + 6u)); }
mat4 pose_mat4(uint o) {
    return mat4(vec4(pose[o], pose[o + 1u], pose[o + 2u], pose[o + 3u]),
                vec4(pose[o + 4u], pose[o + 5u], pose[o + 6u], pose[o + 7u]),
                vec4(pose[o + 8u], pose[o + 9u], pose[o + 10u], pose[o + 11u]),
                vec4(pose[o + 12u], pose[o + 13u], pose[o + 14u], pose[o + 15u]));
}
