// The march of march.glsl taken apart into what does not depend on the fitted values, so a trial
// can be evaluated on the CPU for any sigma_t, rho, L_m and light emission (see usdfog/trials.py):
//   L = sum_l I_l [ rho sigma_t sum_k c_lk exp(-sigma_t tau_lk) + s_l exp(-sigma_t tau_l) ]
//       + rho L_m (1 - exp(-sigma_t D))
// Record per pixel: D, then per light (s_l.rgb, tau_l), then per light and node (c_lk.rgb, tau_lk).

#include "common.glsl"
#include "medium.glsl"
#include "raycast.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Pixels { ivec2 pixels[]; };
layout(std430, binding = 3) writeonly buffer Parts { vec4 parts[]; };

uniform int pixel_count;

void main() {
    int index = int(gl_GlobalInvocationID.x);
    if (index >= pixel_count) return;
    ivec2 pixel = pixels[index];
    int stride = 1 + light_count + light_count * steps;
    int base = index * stride;
    vec3 o, d;
    camera_ray(pixel, o, d);
    vec4 hit = texelFetch(gbuffer_position, pixel, 0);
    float t_hit = hit.w > 0.5 ? dot(hit.xyz - o, d) : 1e30;
    vec2 span = medium_span(o, d, t_hit);
    float D = max(span.y - span.x, 0.0);
    parts[base] = vec4(D, hit.w, 0.0, 0.0);

    vec4 nm = texelFetch(gbuffer_normal, pixel, 0);
    for (int i = 0; i < light_count; ++i) {
        float light_path = 0.0;
        vec3 s = hit.w > 0.5 ? surface_term(i, hit.xyz, normalize(nm.xyz), -d, materials[int(nm.w)], light_path)
                             : vec3(0.0);
        parts[base + 1 + i] = vec4(s, D + light_path);
        Nodes q = nodes(i, o, d, span.x, span.y);
        for (int k = 0; k < steps; ++k) {
            float path = 0.0;
            vec3 c = D > 0.0 ? node(i, o, d, span.x, q, k, path) * q.weight : vec3(0.0);
            parts[base + 1 + light_count + i * steps + k] = vec4(c, path);
        }
    }
}
