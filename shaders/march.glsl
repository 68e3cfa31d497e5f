// Radiance along camera rays (thesis Eq. 3.1 with 4.8-4.10, made physically consistent):
//   L = T(x_o, x_s) L_surf(x_s)
//     + integral over the ray inside the fog box of T(x_o, x_t) [ sigma_s f sum_l I_l V_l T(x_t, x_l) / d_l^2
//                                                               + sigma_s L_m ] dt
// with sigma_s = rho sigma_t and f = 1/(4 pi). The single-scattering integral uses the quadrature
// of raycast.glsl (`steps` nodes per light); the L_m term is exact: rho L_m (1 - exp(-sigma_t D)).

#include "common.glsl"
#include "medium.glsl"
#include "raycast.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Pixels { ivec2 pixels[]; };
layout(std430, binding = 3) writeonly buffer Radiance { vec4 radiance[]; };

uniform int pixel_count;
uniform int light_begin;      // this dispatch's lights (usdfog/render batches them under llvmpipe's loop limit)
uniform int light_end;

void main() {
    int index = int(gl_GlobalInvocationID.x);
    if (index >= pixel_count) return;
    ivec2 pixel = pixels[index];
    vec3 o, d;
    vec4 hit;
    float t_hit;
    vec2 span;
    view_ray(pixel, o, d, hit, t_hit, span);
    float D = max(span.y - span.x, 0.0);          // the view ray's length in the fog
    float depth = span_depth(o, d, span);         // and its fog path (D in uniform fog)

    vec3 L = vec3(0.0);
    vec4 nm = texelFetch(gbuffer_normal, pixel, 0);
    Material m = materials[int(nm.w)];
    for (int i = light_begin; i < light_end; ++i) {
        float light_path;
        vec3 s = view_term(i, hit, nm, m, -d, light_path);
        L += lights[i].intensity_slot.rgb * s * exp(-sigma_t * (depth + light_path));
    }
    if (D > 0.0) {
        if (light_begin == 0) L += rho * L_m * (1.0 - exp(-sigma_t * depth));
        for (int i = light_begin; i < light_end; ++i) {
            Nodes q = nodes(i, o, d, span.x, span.y);
            vec3 sum = vec3(0.0);
            float v_lo = 1.0;
            for (int k = 0; k < steps; ++k) {
                float path;
                vec3 c = node(i, o, d, span.x, q, k, v_lo, path);
                sum += c * exp(-sigma_t * path);
            }
            L += rho * sigma_t * q.weight * lights[i].intensity_slot.rgb * sum;
        }
    }
    radiance[index] = vec4(L, 1.0);
}
