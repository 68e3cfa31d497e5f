// The lights' direct light at arbitrary points, per unit of each emitter's intensity: what the
// indirect light (usdfog/indirect/) is lit by. For a point of fog, the fluence factor
// shaping / d^2 * V (a sphere emitter) or V (a distant one); for a point of surface (normal.w 1),
// the irradiance factor, the same times max(n . w_l, 0) with the surface's shadow-map offset, as
// raycast.glsl's surface_term. Both with the light path's length in the fog (the transmittance's
// exp(-sigma_t path) is applied by the caller, for any sigma_t).
//   record (point p, emitter i): vec4(rgb factor, light path)

#include "common.glsl"
#include "medium.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Points { vec4 points[]; };     // xyz; then normal xyz, w 1 surface
layout(std430, binding = 3) writeonly buffer Direct { vec4 direct[]; };

uniform int point_count;
uniform int light_count;
uniform int light_begin;      // this dispatch's emitters (usdfog/render batches them under llvmpipe's loop limit)
uniform int light_end;
uniform float near_field;

void main() {
    int index = int(gl_GlobalInvocationID.x);
    if (index >= point_count) return;
    vec3 x = points[2 * index].xyz;
    vec4 normal = points[2 * index + 1];
    bool surface = normal.w > 0.5;
    vec3 n = normal.xyz;
    for (int i = light_begin; i < light_end; ++i) {
        Light light = lights[i];
        vec3 wl;
        vec3 g;
        float path, texel;
        if (light_kind(i) == LIGHT_SPHERE) {
            vec3 to_light = light.position_kind.xyz - x;
            float dist = max(length(to_light), max(light.axis_radius.w, near_field));
            wl = to_light / max(length(to_light), 1e-30);
            g = shaping_factor(light, -wl) / (dist * dist);
            path = length_in_box(x, light.position_kind.xyz);
            texel = 2.0 * dist / float(shadow_size);
        } else {
            wl = -light.axis_radius.xyz;
            g = vec3(1.0);
            path = ray_length_in_box(x, wl);
            texel = 2.0 * light.axis_radius.w / float(shadow_size);
        }
        if (surface) {
            float cos_l = dot(n, wl);
            g *= cos_l > 0.0 ? cos_l * visibility(i, x + n * 1.5 * texel) : 0.0;
        } else {
            g *= visibility(i, x);
        }
        direct[index * light_count + i] = vec4(g, path);
    }
}
