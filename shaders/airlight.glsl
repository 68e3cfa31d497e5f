// The closed form of Sun, Ramamoorthi, Narasimhan & Nayar 2005 (usdfog/analytic.py states it) for
// frame.glsl built with CLOSED 1: the in-scatter of an isotropic point light in a homogeneous fog
// along a ray segment, with the light and the segment inside the fog box. Needs medium.glsl.
//
// With s = t - b along the ray (b its closest point to the light, h its distance), d = sqrt(h^2 + s^2)
// and x = (s + d) / h, dt / d^2 = 2 dx / (h (1 + x^2)) and t - ta + d = (b - ta) + h x, so
//   f integral exp(-sigma_t (t - ta + d)) / d^2 dt
//     = 1 / (2 pi h) [T(s0) Im U(z0) - T(s1) Im U(z1)],   z = sigma_t (s + d) - i sigma_t h,
// T(s) = exp(-sigma_t (t - ta + d)) the transmittance of view plus light path at the end, and
// U(z) = exp(z) E1(z), since integral exp(-a x) / (1 + x^2) dx = Im integral exp(-a x) / (x - i) dx.

const float EULER_GAMMA = 0.5772156649015329;

vec2 complex_mul(vec2 a, vec2 b) {
    return vec2(a.x * b.x - a.y * b.y, a.x * b.y + a.y * b.x);
}

// U(z) = exp(z) E1(z) for Re z >= 0: E1's power series within |z| < 1.5 (12 terms), else the
// continued fraction 1 / (z + 1 - 1 / (z + 3 - 4 / (z + 5 - ... - n^2 / (z + 2n + 1)))) (20 levels);
// both within about 1e-6 of |U| in float32 there (tests/test_render_closed_form.py checks them
// against scipy's exp1). Both are evaluated for every lane (llvmpipe runs both sides of a branch).
vec2 exp_e1(vec2 z) {
    vec2 term = vec2(1.0, 0.0), sum = vec2(0.0);
    for (int k = 1; k <= 12; ++k) {
        term = complex_mul(term, -z) / float(k);
        sum += term / float(k);
    }
    vec2 e1 = vec2(-EULER_GAMMA - log(length(z)), -atan(z.y, z.x)) - sum;
    vec2 series = exp(z.x) * complex_mul(vec2(cos(z.y), sin(z.y)), e1);
    vec2 f = z + vec2(41.0, 0.0);
    for (int k = 20; k >= 1; --k)
        f = z + vec2(float(2 * k - 1), 0.0) - float(k * k) * vec2(f.x, -f.y) / dot(f, f);
    vec2 fraction = vec2(f.x, -f.y) / dot(f, f);
    return dot(z, z) < 1.5 * 1.5 ? series : fraction;
}

// sigma_t (s + d) without the cancellation of s + d where s << -h.
float optical_x(float s, float h) {
    float d = sqrt(h * h + s * s);
    return sigma_t * (s < 0.0 ? h * h / (d - s) : s + d);
}

// f integral over s in [s0, s1] of exp(-sigma_t ((s - s0) + d)) / d^2 ds, per unit intensity: the
// view path measured from s0.
float airlight(float h, float s0, float s1) {
    float y = max(sigma_t * h, 1e-30);
    float d0 = sqrt(h * h + s0 * s0), d1 = sqrt(h * h + s1 * s1);
    float T0 = exp(-sigma_t * d0), T1 = exp(-sigma_t * ((s1 - s0) + d1));
    float u0 = exp_e1(vec2(optical_x(s0, h), -y)).y, u1 = exp_e1(vec2(optical_x(s1, h), -y)).y;
    return (T0 * u0 - T1 * u1) / (2.0 * PI * h);
}
