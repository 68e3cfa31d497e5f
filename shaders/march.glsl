// Radiance along camera rays (thesis Eq. 3.1 with 4.8-4.10, made physically consistent):
//   L = T(x_o, x_s) L_surf(x_s)
//     + integral over the ray inside the fog box of T(x_o, x_t) [ sigma_s f sum_l I_l V_l T(x_t, x_l) / d_l^2
//                                                               + sigma_s L_m ] dt
// The single-scattering integral is evaluated per light with `steps` midpoints equally spaced in
// the angle seen from the light (t = b + h tan(theta)), which cancels the 1/d^2 peak exactly
// (dt / d^2 = dtheta / h): the deterministic form of equiangular sampling. The L_m term is exact.

#include "common.glsl"
#include "medium.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Pixels { ivec2 pixels[]; };
layout(std430, binding = 3) writeonly buffer Radiance { vec4 radiance[]; };

uniform sampler2D gbuffer_position;   // xyz, w 1 on a hit
uniform sampler2D gbuffer_normal;     // xyz, w material index
uniform mat4 world_from_camera;
uniform vec4 window;                  // x_min, x_max, y_min, y_max
uniform ivec2 resolution;
uniform bool orthographic;
uniform int pixel_count;
uniform int light_count;
uniform int steps;
uniform float near_field;             // smallest light distance the 1/d^2 law is evaluated at,
                                      // for lights of zero radius

// Normalised Phong (Eq. 4.8 with energy-conserving lobes), lit with 1/d^2 falloff, shadows and
// light-path transmittance.
vec3 surface_radiance(vec3 x, vec3 n, vec3 wo, Material m) {
    if (dot(n, wo) < 0.0) n = -n;
    vec3 L = vec3(0.0);
    for (int i = 0; i < light_count; ++i) {
        Light light = lights[i];
        vec3 wl;          // unit direction to the light
        vec3 E;           // irradiance on a surface facing the light, before shadow and fog
        float tau;        // optical depth of the light path
        float texel;      // world size of a shadow-map texel at x, for the normal offset
        if (int(light.position_kind.w) == LIGHT_SPHERE) {
            vec3 to_light = light.position_kind.xyz - x;
            float dist = max(length(to_light), max(light.axis_radius.w, near_field));
            wl = to_light / length(to_light);
            E = light.intensity_slot.rgb * shaping_factor(light, -wl) / (dist * dist);
            texel = 2.0 * dist / float(shadow_size);
            tau = sigma_t * length_in_box(x, light.position_kind.xyz);
        } else {
            wl = -light.axis_radius.xyz;
            E = light.intensity_slot.rgb;
            tau = sigma_t * ray_length_in_box(x, wl);
            texel = 2.0 * light.axis_radius.w / float(shadow_size);
        }
        float cos_l = dot(n, wl);
        if (cos_l <= 0.0) continue;
        float V = visibility(i, x + n * 1.5 * texel);
        vec3 r = reflect(-wl, n);
        float n_s = m.ks_shininess.w;
        vec3 f = m.kd.rgb / PI + m.ks_shininess.rgb * (n_s + 2.0) / (2.0 * PI)
                 * pow(max(dot(r, wo), 0.0), n_s);
        L += f * E * cos_l * V * exp(-tau);
    }
    return L;
}

// sigma_s f I_l integral of T(x_o, x_t) V T(x_t, x_l) / d^2 over t in [ta, tb], for sphere light i.
vec3 inscatter_sphere(int i, vec3 o, vec3 d, float ta, float tb) {
    Light light = lights[i];
    vec3 p = light.position_kind.xyz;
    float b = dot(p - o, d);                          // ray parameter closest to the light
    // Distance of the ray from the light; rays through the lamp's sphere see its glow as if they
    // grazed it, so a lamp seen directly is bright but finite.
    float h = max(length(o + b * d - p), max(light.axis_radius.w, near_field));
    float theta_a = atan((ta - b) / h);
    float theta_b = atan((tb - b) / h);
    float dtheta = (theta_b - theta_a) / float(steps);
    vec3 sum = vec3(0.0);
    for (int k = 0; k < steps; ++k) {
        float theta = theta_a + (float(k) + 0.5) * dtheta;
        float t = b + h * tan(theta);
        vec3 x = o + t * d;
        vec3 to_x = x - p;
        float dist = length(to_x);
        float T_view = exp(-sigma_t * (t - ta));
        float T_light = exp(-sigma_t * min(ray_length_in_box(x, -to_x / dist), dist));
        sum += T_view * T_light * visibility(i, x) * shaping_factor(light, to_x / dist);
    }
    return rho * sigma_t * INV_4PI * light.intensity_slot.rgb * sum * (dtheta / h);
}

// The same for distant light i: midpoints equally spaced in t (the integrand has no peak).
vec3 inscatter_distant(int i, vec3 o, vec3 d, float ta, float tb) {
    Light light = lights[i];
    vec3 wl = -light.axis_radius.xyz;
    float dt = (tb - ta) / float(steps);
    vec3 sum = vec3(0.0);
    for (int k = 0; k < steps; ++k) {
        float t = ta + (float(k) + 0.5) * dt;
        vec3 x = o + t * d;
        sum += exp(-sigma_t * (t - ta + ray_length_in_box(x, wl))) * visibility(i, x);
    }
    return rho * sigma_t * INV_4PI * light.intensity_slot.rgb * sum * dt;
}

void main() {
    int index = int(gl_GlobalInvocationID.x);
    if (index >= pixel_count) return;
    ivec2 pixel = pixels[index];

    // Camera ray through the pixel centre.
    vec2 uv = (vec2(pixel) + 0.5) / vec2(resolution);
    vec2 s = vec2(mix(window.x, window.y, uv.x), mix(window.w, window.z, uv.y));
    vec3 o, d;
    if (orthographic) {
        o = (world_from_camera * vec4(s, 0.0, 1.0)).xyz;
        d = normalize(mat3(world_from_camera) * vec3(0.0, 0.0, -1.0));
    } else {
        o = world_from_camera[3].xyz;
        d = normalize(mat3(world_from_camera) * vec3(s, -1.0));
    }

    vec4 hit = texelFetch(gbuffer_position, pixel, 0);
    float t_hit = hit.w > 0.5 ? dot(hit.xyz - o, d) : 1e30;

    vec3 L = vec3(0.0);
    float ta = 0.0, tb = 0.0;
    if (has_medium) {
        vec2 span = box_interval(o, d);
        ta = max(span.x, 0.0);
        tb = min(span.y, t_hit);
    }
    if (hit.w > 0.5) {
        vec4 nm = texelFetch(gbuffer_normal, pixel, 0);
        vec3 Ls = surface_radiance(hit.xyz, normalize(nm.xyz), -d, materials[int(nm.w)]);
        L += exp(-sigma_t * max(tb - ta, 0.0)) * Ls;
    }
    if (tb > ta) {
        L += rho * L_m * (1.0 - exp(-sigma_t * (tb - ta)));
        for (int i = 0; i < light_count; ++i) {
            L += int(lights[i].position_kind.w) == LIGHT_SPHERE
                ? inscatter_sphere(i, o, d, ta, tb) : inscatter_distant(i, o, d, ta, tb);
        }
    }
    radiance[index] = vec4(L, 1.0);
}
