// Full-frame renders to a tolerance (usdfog/render/quadrature.py `Quadrature`): the radiance of march.glsl,
// README "Rendering model", with a quadrature whose cost follows the lit intervals a ray crosses
// instead of a fixed step count. The fits keep march.glsl and decompose.glsl.
//
// Per light, in the quadrature coordinate u of raycast.glsl (theta seen from a sphere light, where
// dt / d^2 = du / h cancels the 1/d^2 peak; t for a distant light), the in-scatter integrand
// V(u) shaping(u) exp(-sigma_t path(u)) is smooth except where V steps. So:
//   1. scan (scan.glsl, lights built with SCAN 1): the cells of `scan` where V changes, each
//      halved `halvings` times, to where V changes (at most MAX_EDGES edges);
//   2. the lit intervals between edges, in panels of ORDER Gauss-Legendre nodes (inscatter).
// A light with nothing in its shadow maps in front of the fog (usdfog/render) is built with SCAN 0:
// no step 1, one lit interval.
//
// llvmpipe runs every instruction of the shader for every SIMD lane, both sides of every `if`
// (on a uniform too) and a loop until its slowest lane is done. So a program is built for one
// kind of light (render/quadrature.py `LightPath`: LIGHT_KIND, SCAN, SHAPING, IN_FOG) and what those lights do
// not need is compiled out, and loops run over what a ray needs, not over fixed maxima.
//
// Each record is written once per dispatch over a batch of lights [light_begin, light_end) of the
// light table, which the host uploads in batch order (llvmpipe stops an invocation's loops after
// 65535 iterations in all, usdfog/render); the host adds the batches in order, so a pixel's value does
// not depend on the tile it was in.
// With AOVS the record is, per pixel: (ambient rgb, view transmittance), then per light of the
// batch (in-scatter rgb, 0) and (surface rgb, 0); else one vec4: the batch's radiance.

#include "common.glsl"
#include "medium.glsl"
#include "raycast.glsl"
#include "scan.glsl"
#include "airlight.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Pixels { ivec2 pixels[]; };
layout(std430, binding = 3) writeonly buffer Radiance { vec4 radiance[]; };

uniform int pixel_count;
uniform int light_begin;      // this dispatch's lights
uniform int light_end;
uniform int panels;           // Gauss-Legendre panels across a ray's whole span

#if ORDER == 2
const float GL_X[2] = float[2](-0.5773502691896258, 0.5773502691896258);
const float GL_W[2] = float[2](1.0, 1.0);
#elif ORDER == 3
const float GL_X[3] = float[3](-0.7745966692414834, 0.0, 0.7745966692414834);
const float GL_W[3] = float[3](0.5555555555555556, 0.8888888888888888, 0.5555555555555556);
#elif ORDER == 4
const float GL_X[4] = float[4](-0.8611363115940526, -0.3399810435848563, 0.3399810435848563, 0.8611363115940526);
const float GL_W[4] = float[4](0.3478548451374538, 0.6521451548625461, 0.6521451548625461, 0.3478548451374538);
#elif ORDER == 6
const float GL_X[6] = float[6](-0.9324695142031521, -0.6612093864662645, -0.2386191860831969,
                               0.2386191860831969, 0.6612093864662645, 0.9324695142031521);
const float GL_W[6] = float[6](0.1713244923791704, 0.3607615730481386, 0.4679139345726910,
                               0.4679139345726910, 0.3607615730481386, 0.1713244923791704);
#else
#error "ORDER must be 2, 3, 4 or 6"
#endif

// The smooth part of the integrand at t: shaping times the transmittance of light plus view path.
vec3 smooth_part(int i, vec3 o, vec3 d, float ta, float t) {
    vec3 x = o + t * d;
#if LIGHT_KIND == 0   // LIGHT_SPHERE
    vec3 to_x = x - lights[i].position_kind.xyz;
    float dist = length(to_x);
#ifdef VARYING_DENSITY     // the fog paths' integrals of density, and sigma_s(x) / sigma_s
    float path = view_depth(o, d, ta, t) + length_in_box(x, lights[i].position_kind.xyz);
    return density(x) * shaping_factor(lights[i], to_x / dist) * exp(-sigma_t * path);
#else
#if IN_FOG            // the light inside the fog box: its path to x lies wholly in the fog
    float path = (t - ta) + dist;
#else
    float path = (t - ta) + min(ray_length_in_box(x, -to_x / dist), dist);
#endif
    return shaping_factor(lights[i], to_x / dist) * exp(-sigma_t * path);
#endif
#else
    return vec3(density(x) * exp(-sigma_t * (view_depth(o, d, ta, t) + ray_length_in_box(x, -lights[i].axis_radius.xyz))));
#endif
}

#if CLOSED
// The same integral in closed form (airlight.glsl), for an isotropic sphere light inside the fog
// box that nothing shadows in the fog, and through whose sphere no pixel's ray passes (usdfog/render
// `LightPath.closed`: then h is the ray's true distance from the light, as the closed form needs).
vec3 inscatter(int i, vec3 o, vec3 d, float ta, float tb) {
    vec3 p = lights[i].position_kind.xyz;
    float b = dot(p - o, d);
    float h = max(length(o + b * d - p), max(lights[i].axis_radius.w, near_field));
    return vec3(tb > ta ? airlight(h, ta - b, tb - b) : 0.0);
}
#else
// sigma_s f integral of V shaping T / d^2 dt over the ray's span [ta, tb] for light i, per unit
// intensity and per unit sigma_s (the caller multiplies rho sigma_t I): smooth_part over the lit
// intervals (all of the span without SCAN), in panels of ORDER Gauss-Legendre nodes, in one loop
// over panels, interval after interval. The panels are equal in a coordinate where the integrand
// is smooth:
// - sphere lights without shaping: w = asinh((t - b) / h) = asinh(tan u), where t = b + h sinh w,
//   d = h cosh w and dt / d^2 = dw / (h cosh w): the integrand exp(-sigma_t h e^w) sech w times
//   exp(-sigma_t (b - ta)) (the light in the fog) is analytic and bounded in the strip
//   |Im w| < pi / 2, so equal panels converge at one rate along the whole ray; in u it has an
//   essential singularity at u = +-pi/2, just beyond the span's ends;
// - sphere lights with shaping: u, which spaces the cone's edges (kinks in the direction from the
//   light) evenly, with panels no longer than `reach` in t (the transmittance falls steeply
//   towards u = +-pi/2 in u, on the scale 1 / sigma_t in t);
// - distant lights: t.
// A panel is at least width / 16 wide (width = the span / `panels`), so the lit intervals take at
// most 16 panels, plus one cut short at each interval's end (render/quadrature.py's loop bound).
#if LIGHT_KIND == 0 && SHAPING == 0
#define IN_W 1
#else
#define IN_W 0
#endif
vec3 inscatter(int i, vec3 o, vec3 d, float ta, float tb) {
    Nodes q = nodes(i, o, d, ta, tb);                 // b, h, start; delta is of no use here
    float ua = q.start;
#if LIGHT_KIND == 0
    float ub = atan((tb - q.b) / q.h);
    float jacobian = INV_4PI / q.h;
#else
    float ub = tb;
    float jacobian = INV_4PI;
#endif
    float v0 = 1.0;
    int n = 0;
#if SCAN
    n = scan_edges(i, o, d, q, ua, ub, v0);
#endif
#if IN_W
    float wa = asinh((ta - q.b) / q.h), wb = asinh((tb - q.b) / q.h);
#if SCAN
    for (int e = 0; e < n; ++e) EDGE(e) = asinh(tan(EDGE(e)));
#endif
#else
    float wa = ua, wb = ub;
#endif
    float width = (wb - wa) / float(panels);
    float reach = sigma_t > 0.0 ? 16.0 / (sigma_t * float(panels)) : 1e30;
    // the lit intervals [bound(2j), bound(2j + 1)] of the list wa (when lit there), the edges, wb
    // (when lit there)
    int first = v0 > 0.5 ? 1 : 0;
    int intervals = (n + first + ((n & 1) == 0 ? first : 1 - first)) / 2;
    float w = first == 1 ? wa : EDGE(0);
    float e = 1 - first < n ? EDGE(1 - first) : wb;
    vec3 sum = vec3(0.0);
    int j = 0;
    for (int p = 0; p < 16 * panels + MAX_EDGES / 2 + 1 && j < intervals; ++p) {
        float next = w + width;
#if LIGHT_KIND == 0 && !IN_W
        next = min(next, atan((q.h * tan(w) + reach) / q.h));
#endif
        next = min(e, max(next, w + width / 16.0));
        float mid = 0.5 * (w + next), half_h = 0.5 * (next - w);
        vec3 panel = vec3(0.0);
        for (int g = 0; g < ORDER; ++g) {
            float x = mid + half_h * GL_X[g];
#if IN_W
            panel += GL_W[g] / cosh(x) * smooth_part(i, o, d, ta, q.b + q.h * sinh(x));
#else
            panel += GL_W[g] * smooth_part(i, o, d, ta, node_t(i, q, x));
#endif
        }
        sum += half_h * panel;
        w = next;
        if (w >= e) {     // on to the next lit interval
            ++j;
            int a = 2 * j - first, b = 2 * j + 1 - first;
            w = a < 0 ? wa : EDGE(clamp(a, 0, MAX_EDGES - 1));
            e = b < n ? EDGE(clamp(b, 0, MAX_EDGES - 1)) : wb;
        }
    }
    return jacobian * sum;
}
#endif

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
    vec4 nm = texelFetch(gbuffer_normal, pixel, 0);
    Material m = materials[int(nm.w)];

    vec3 ambient = light_begin == 0 && D > 0.0 ? vec3(rho * L_m * (1.0 - exp(-sigma_t * depth))) : vec3(0.0);
#ifdef AOVS
    int stride = 1 + 2 * (light_end - light_begin);
    radiance[index * stride] = vec4(ambient, exp(-sigma_t * depth));
#endif
    vec3 L = ambient;
    for (int i = light_begin; i < light_end; ++i) {
        float light_path;
        vec3 surface = lights[i].intensity_slot.rgb * view_term(i, hit, nm, m, -d, light_path)
                       * exp(-sigma_t * (depth + light_path));
        vec3 fog = vec3(0.0);
        if (D > 0.0)
            fog = rho * sigma_t * lights[i].intensity_slot.rgb * inscatter(i, o, d, span.x, span.y);
#ifdef AOVS
        int slot = index * stride + 1 + 2 * (i - light_begin);
        radiance[slot] = vec4(fog, 0.0);
        radiance[slot + 1] = vec4(surface, 0.0);
#endif
        L += surface + fog;
    }
#ifndef AOVS
    radiance[index] = vec4(L, 1.0);
#endif
#ifdef SCAN_STATS
    radiance[index] = scan_stats;
#endif
}
