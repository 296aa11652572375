// The plate camera's projection with its lens distortion (DESIGN.md "Camera lens distortion": OpenCV's
// Brown-Conrady model on x = X / -Z, y = -Y / -Z, y down; pixel (fx xd + cx, fy yd + cy)), shared by every pass
// that puts a camera-space point on the plate (UV pass, texel list, both shadow passes) so that the plate
// sample, its Jacobian and the shadow map all see the same pixel. camera.py's Distortion is the host's copy.
uniform bool lens_on;           // false: the pinhole expressions, exactly as without distortion
uniform float lens_k1, lens_k2, lens_p1, lens_p2, lens_k3;
uniform float lens_fold_r2;     // beyond this r^2 the radial factor is held (the polynomial turns back there)

// radial factor R(r^2) and dR/d(r^2), held beyond lens_fold_r2
vec2 lens_radial(float r2) {
    float s = min(r2, lens_fold_r2);
    float radial = 1.0 + s * (lens_k1 + s * (lens_k2 + s * lens_k3));
    float d_radial = r2 > lens_fold_r2 ? 0.0 : lens_k1 + s * (2.0 * lens_k2 + 3.0 * lens_k3 * s);
    return vec2(radial, d_radial);
}

vec2 lens_distort(vec2 q) {
    float r2 = dot(q, q);
    float radial = lens_radial(r2).x;
    return vec2(q.x * radial + 2.0 * lens_p1 * q.x * q.y + lens_p2 * (r2 + 2.0 * q.x * q.x),
                q.y * radial + lens_p1 * (r2 + 2.0 * q.y * q.y) + 2.0 * lens_p2 * q.x * q.y);
}

// pixel of camera point pc; k = (fx, fy, cx, cy)
vec2 camera_to_pixel(vec3 pc, vec4 k) {
    float d = -pc.z;
    if (!lens_on) return vec2(k.z + k.x * pc.x / d, k.w - k.y * pc.y / d);
    return k.zw + k.xy * lens_distort(vec2(pc.x / d, -pc.y / d));
}

// d(pixel)/d(camera point): rows jx = d(px.x)/d(pc), jy = d(px.y)/d(pc)
void pixel_jacobian(vec3 pc, vec4 k, out vec3 jx, out vec3 jy) {
    float d = -pc.z;
    if (!lens_on) {
        jx = vec3(k.x / d, 0.0, k.x * pc.x / (d * d));
        jy = vec3(0.0, -k.y / d, -k.y * pc.y / (d * d));
        return;
    }
    vec2 q = vec2(pc.x / d, -pc.y / d);
    vec2 rad = lens_radial(dot(q, q));
    float a = rad.x + 2.0 * q.x * q.x * rad.y + 2.0 * lens_p1 * q.y + 6.0 * lens_p2 * q.x;  // dxd/dx
    float b = 2.0 * q.x * q.y * rad.y + 2.0 * lens_p1 * q.x + 2.0 * lens_p2 * q.y;          // dxd/dy = dyd/dx
    float c = rad.x + 2.0 * q.y * q.y * rad.y + 6.0 * lens_p1 * q.y + 2.0 * lens_p2 * q.x;  // dyd/dy
    vec3 qx = vec3(1.0 / d, 0.0, q.x / d);   // dx/d(pc)
    vec3 qy = vec3(0.0, -1.0 / d, q.y / d);  // dy/d(pc)
    jx = k.x * (a * qx + b * qy);
    jy = k.y * (b * qx + c * qy);
}
