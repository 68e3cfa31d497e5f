// The march of march.glsl taken apart into what does not depend on the fitted values, so a trial
// can be evaluated on the CPU for any sigma_t, rho, L_m and light emission (see usdfog/trials.py):
//   L = sum_l I_l [ rho sigma_t A_l(sigma_t) + s_l exp(-sigma_t tau_l) ] + rho L_m (1 - exp(-sigma_t D))
//   A_l(sigma_t) = sum_k c_lk exp(-sigma_t tau_lk)
// Record per pixel: D, then per light (s_l.rgb, tau_l), then per light either every node
// (c_lk.rgb, tau_lk), or with TABULATE defined A_l at the 48 sigma_grid values (rgb), then
// -dA_l/dsigma_t = sum_k c_lk tau_lk exp(-sigma_t tau_lk) at the same values (rgb), for a cubic
// Hermite table that needs no spline solve: the table's exponentials are taken here, in the
// march, instead of reading back and re-summing every node.
// The 48 sums are written out, not looped over: llvmpipe stops a shader's loops after 65535
// iterations in all (gallivm's loop limiter), which a loop per node would reach at 3 lights x 440 steps.

#include "common.glsl"
#include "medium.glsl"
#include "raycast.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Pixels { ivec2 pixels[]; };
layout(std430, binding = 3) writeonly buffer Parts { vec4 parts[]; };

uniform int pixel_count;
uniform int light_begin;      // this dispatch's lights, whose records it writes (usdfog/render batches them)
uniform int light_end;
#ifdef TABULATE
const int PER_LIGHT = 96;
uniform vec4 sigma_grid[12];
#define ADD(m) { vec4 w = exp(-sigma_grid[m] * path), wt = w * path; \
    r[m] += c.r * w; g[m] += c.g * w; b[m] += c.b * w; rt[m] += c.r * wt; gt[m] += c.g * wt; bt[m] += c.b * wt; }
#else
#define PER_LIGHT steps
#endif

void main() {
    int index = int(gl_GlobalInvocationID.x);
    if (index >= pixel_count) return;
    ivec2 pixel = pixels[index];
    int stride = 1 + light_count + light_count * PER_LIGHT;
    int base = index * stride;
    vec3 o, d;
    vec4 hit;
    float t_hit;
    vec2 span;
    view_ray(pixel, o, d, hit, t_hit, span);
    float D = max(span.y - span.x, 0.0);
    float depth = span_depth(o, d, span);         // the fog path (D in uniform fog)
    parts[base] = vec4(depth, hit.w, 0.0, 0.0);

    vec4 nm = texelFetch(gbuffer_normal, pixel, 0);
    Material m = materials[int(nm.w)];
    for (int i = light_begin; i < light_end; ++i) {
        float light_path;
        vec3 s = view_term(i, hit, nm, m, -d, light_path);
        parts[base + 1 + i] = vec4(s, depth + light_path);
        int out_base = base + 1 + light_count + i * PER_LIGHT;
#ifdef TABULATE
        vec4 r[12], g[12], b[12], rt[12], gt[12], bt[12];
        r[0] = r[1] = r[2] = r[3] = r[4] = r[5] = r[6] = r[7] = r[8] = r[9] = r[10] = r[11] = vec4(0.0);
        g = b = rt = gt = bt = r;
#endif
        if (D > 0.0) {
            Nodes q = nodes(i, o, d, span.x, span.y);
            float v_lo = 1.0;
            for (int k = 0; k < steps; ++k) {
                float path = 0.0;
                vec3 c = node(i, o, d, span.x, q, k, v_lo, path) * q.weight;
#ifdef TABULATE
                ADD(0) ADD(1) ADD(2) ADD(3) ADD(4) ADD(5) ADD(6) ADD(7) ADD(8) ADD(9) ADD(10) ADD(11)
#else
                parts[out_base + k] = vec4(c, path);
#endif
            }
        }
#ifdef TABULATE
        for (int m = 0; m < 12; ++m)
            for (int e = 0; e < 4; ++e) {
                parts[out_base + 4 * m + e] = vec4(r[m][e], g[m][e], b[m][e], 0.0);
                parts[out_base + 48 + 4 * m + e] = vec4(rt[m][e], gt[m][e], bt[m][e], 0.0);
            }
#else
        else for (int k = 0; k < steps; ++k) parts[out_base + k] = vec4(0.0);
#endif
    }
}
