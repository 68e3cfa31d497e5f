// Full-frame renders to a tolerance (usdfog/render.py `Quadrature`): the radiance of march.glsl,
// README "Rendering model", with a quadrature whose cost follows the lit intervals a ray crosses
// instead of a fixed step count. The fits keep march.glsl and decompose.glsl.
//
// Per light, in the quadrature coordinate u of raycast.glsl (theta seen from a sphere light, where
// dt / d^2 = du / h cancels the 1/d^2 peak; t for a distant light), the in-scatter integrand
// V(u) shaping(u) exp(-sigma_t path(u)) is smooth except where V steps. So:
//   1. scan: V at `scan` + 1 equally spaced u (shadowed lights only), noting the cells where it
//      changes (at most MAX_EDGES);
//   2. edges: each such cell halved `halvings` times, to where V changes;
//   3. the lit intervals between edges, each in panels of ORDER Gauss-Legendre nodes, no wider
//      than the span / `panels` and no longer in t than 4 / (sigma_t panels) (see integrate).
// A light with no shadow slot, or nothing in its shadow map near enough to shadow the fog
// (focus_tint.w 0, render.py), does no step 1 or 2.
// Every branch here is on values shared by the SIMD lanes (uniforms, the light index) or is a loop
// whose trip count is the lanes' largest: llvmpipe runs both sides of a divergent `if` for every
// lane, which is what made the bisection of raycast.glsl's node() cost every node.
//
// Each record is written once per dispatch over a batch of lights [light_begin, light_end)
// (llvmpipe stops an invocation's loops after 65535 iterations in all, render.py); the host adds
// the batches in order, so a pixel's value does not depend on the tile or batch it was in.
// With AOVS the record is, per pixel: (ambient rgb, view transmittance), then per light of the
// batch (in-scatter rgb, 0) and (surface rgb, 0); else one vec4: the batch's radiance.

#include "common.glsl"
#include "medium.glsl"
#include "raycast.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Pixels { ivec2 pixels[]; };
layout(std430, binding = 3) writeonly buffer Radiance { vec4 radiance[]; };

uniform int pixel_count;
uniform int light_begin;      // this dispatch's lights
uniform int light_end;
uniform int panels;           // Gauss-Legendre panels across a ray's whole span
uniform int scan;             // visibility samples across the span (shadowed lights)
uniform int halvings;         // bisection steps per shadow edge
uniform sampler2D shadow_blocks;   // render.py: per BLOCK^2 texels of a cube face (with its
                                   // neighbours) the nearest and farthest occluder distance
uniform sampler2D shadow_blocks2;  // the same per BLOCK2^2 blocks
const int BLOCK = 8;               // render.py BLOCK: texels per block side, scan samples per group
const int BLOCK2 = 8;              // render.py BLOCK2: blocks per coarse block side, groups per coarse group

// The cube-map texel of v (from the light) within its face, and the face.
ivec2 face_texel(vec3 v, out int face) {
    vec3 a = abs(v);
    face = a.x >= a.y && a.x >= a.z ? (v.x >= 0.0 ? 0 : 1) : a.y >= a.z ? (v.y >= 0.0 ? 2 : 3) : (v.z >= 0.0 ? 4 : 5);
    float z = face == 0 ? v.x : face == 1 ? -v.x : face == 2 ? v.y : face == 3 ? -v.y : face == 4 ? v.z : -v.z;
    float r = face == 0 ? v.z : face == 1 ? -v.z : face == 4 ? -v.x : v.x;
    float w = face == 2 ? -v.z : face == 3 ? v.z : v.y;
    return ivec2(clamp(vec2(r, w) / z * 0.5 + 0.5, 0.0, 0.999999) * float(shadow_size));
}

// cube_visibility at the scan sample of angle u, cs = (cos u, sin u), from a sphere light at
// distance h from the ray: the point is at (h / cos u) (cos u e + sin u d) from the light (e the
// unit vector to the ray's closest point, perpendicular = h e), so the face and texel follow from
// cs.x perpendicular + h cs.y d, and the depth test needs no square root or division.
float sample_visibility(vec2 cs, vec3 perpendicular, vec3 d, float h, int slot) {
    int face;
    ivec2 texel = face_texel(cs.x * perpendicular + (h * cs.y) * d, face) + ivec2(face, slot) * shadow_size;
    float keep = 1.0 - 2.0 * (2.0 / float(shadow_size));
    return texelFetch(shadow_atlas, texel, 0).r * cs.x >= h * keep ? 1.0 : 0.0;
}

// The visibility shared by every point of the segment a -> b (from the light; `near` its least
// distance from the light), or -1 where the shadow blocks of `level` (1 fine, 2 coarse) cannot
// tell: the segment must stay in one face within one block of its start's block, and lie wholly
// before the nearest occluder there (lit) or wholly behind the farthest (dark), with the bias of
// cube_visibility.
float segment_visibility(vec3 a, vec3 b, float near, int slot, int level) {
    int face_a, face_b;
    int size = level == 1 ? BLOCK : BLOCK * BLOCK2;
    ivec2 block_a = face_texel(a, face_a) / size, block_b = face_texel(b, face_b) / size;
    if (face_a != face_b || any(greaterThan(abs(block_b - block_a), ivec2(1)))) return -1.0;
    int blocks = (shadow_size + size - 1) / size;
    ivec2 at = block_a + ivec2(face_a, slot) * blocks;
    vec2 occluders = level == 1 ? texelFetch(shadow_blocks, at, 0).rg : texelFetch(shadow_blocks2, at, 0).rg;
    float keep = 1.0 - 2.0 * (2.0 / float(shadow_size));
    return occluders.x >= max(length(a), length(b)) * keep ? 1.0 : occluders.y < near * keep ? 0.0 : -1.0;
}

const int MAX_EDGES = 32;     // render.py _MAX_EDGES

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

// The smooth part of the integrand at u: shaping times the transmittance of light plus view path.
vec3 smooth_part(int i, vec3 o, vec3 d, float ta, Nodes q, float u) {
    Light light = lights[i];
    float t = node_t(i, q, u);
    vec3 x = o + t * d;
    if (int(light.position_kind.w) == LIGHT_SPHERE) {
        vec3 to_x = x - light.position_kind.xyz;
        float dist = length(to_x);
        float path = (t - ta) + min(ray_length_in_box(x, -to_x / dist), dist);
        return shaping_factor(light, to_x / dist) * exp(-sigma_t * path);
    }
    return vec3(exp(-sigma_t * ((t - ta) + ray_length_in_box(x, -light.axis_radius.xyz))));
}

float visible(int i, vec3 o, vec3 d, Nodes q, float u) {
    return visibility(i, o + node_t(i, q, u) * d);
}

// integral of smooth_part over [s, e] in panels no wider than `width` in u, nor (sphere lights)
// longer than `reach` in t: in u the transmittance exp(-sigma_t (t + d)) falls steeply towards
// u = +-pi/2, in t it falls on the scale 1/sigma_t. A panel is at least width / 16 wide, so a
// lit interval takes at most 16 panels per `width` (render.py's loop bound).
vec3 integrate(int i, vec3 o, vec3 d, float ta, Nodes q, float s, float e, float width, float reach) {
    bool sphere = int(lights[i].position_kind.w) == LIGHT_SPHERE;
    vec3 sum = vec3(0.0);
    float u = s;
    for (int p = 0; p < 16 * panels + 1 && u < e; ++p) {
        float next = u + width;
        if (sphere) next = min(next, atan((q.h * tan(u) + reach) / q.h));
        next = min(e, max(next, u + width / 16.0));
        float mid = 0.5 * (u + next), half_h = 0.5 * (next - u);
        vec3 panel = vec3(0.0);
        for (int g = 0; g < ORDER; ++g)
            panel += GL_W[g] * smooth_part(i, o, d, ta, q, mid + half_h * GL_X[g]);
        sum += half_h * panel;
        u = next;
    }
    return sum;
}

// sigma_s f integral of V shaping T / d^2 dt over the ray's span [ta, tb] for light i, per unit
// intensity and per unit sigma_s (the caller multiplies rho sigma_t I).
vec3 inscatter(int i, vec3 o, vec3 d, float ta, float tb) {
    Nodes q = nodes(i, o, d, ta, tb);                 // b, h, start; delta is of no use here
    float ua = q.start;
    float ub = int(lights[i].position_kind.w) == LIGHT_SPHERE ? atan((tb - q.b) / q.h) : tb;
    float jacobian = (int(lights[i].position_kind.w) == LIGHT_SPHERE ? 1.0 / q.h : 1.0) * INV_4PI;
    float width = (ub - ua) / float(panels);
    float reach = sigma_t > 0.0 ? 16.0 / (sigma_t * float(panels)) : 1e30;
    if (!(ub > ua)) return vec3(0.0);
    bool shadowed = shadows && lights[i].intensity_slot.w >= 0.0 && lights[i].focus_tint.w > 0.5;

    // 1. scan: the cells where visibility changes (an even number of changes inside one cell is
    //    not seen, as the fixed-step march does not see a shadow thinner than its cell). Without
    //    shadows on the fog: no samples, lit throughout.
    //    For a sphere light t = b + h tan(u) is taken as b + h sin/cos with (cos, sin) of the
    //    equally spaced angles rotated on from one sample to the next: no tan per sample.
    int samples = shadowed ? scan : 0;
    float cell = (ub - ua) / float(scan);
    bool sphere = int(lights[i].position_kind.w) == LIGHT_SPHERE;
    vec2 cs = vec2(cos(ua), sin(ua));                      // (cos u, sin u) at the sample
    vec2 turn = vec2(cos(cell), sin(cell));
    float v0 = shadowed ? visible(i, o, d, q, ua) : 1.0;
    float v_prev = v0;
    int cells[MAX_EDGES];
    int n = 0;
    //    Sphere lights scan in coarse groups of BLOCK * BLOCK2 samples, then groups of BLOCK: where
    //    a group's segment lies within one face and its distances from the light are all below
    //    the nearest occluder of the shadow block around its start (render.py's blocks, with their
    //    neighbours), or all above the farthest, the whole group is lit, or dark, without looking
    //    at its samples (segment_visibility); a lookup there would give the same answer.
    int slot = int(lights[i].intensity_slot.w);
    vec3 from_light = o - lights[i].position_kind.xyz;
    vec3 perpendicular = from_light + q.b * d;     // from the light to the ray's closest point
    vec2 turn_group = vec2(cos(float(BLOCK) * cell), sin(float(BLOCK) * cell));
    vec2 turn_coarse = vec2(cos(float(BLOCK * BLOCK2) * cell), sin(float(BLOCK * BLOCK2) * cell));
    float t_start = sphere ? q.b + q.h * cs.y / max(cs.x, 1e-7) : ua;
    for (int G = 0; G < samples / (BLOCK * BLOCK2); ++G) {
        int groups = BLOCK2;
        if (sphere) {   // a coarse group of BLOCK * BLOCK2 samples at once
            vec2 cs_end = vec2(cs.x * turn_coarse.x - cs.y * turn_coarse.y, cs.y * turn_coarse.x + cs.x * turn_coarse.y);
            float t_end = q.b + q.h * cs_end.y / max(cs_end.x, 1e-7);
            vec3 a = from_light + t_start * d, b = from_light + t_end * d;
            float near = q.b > t_start && q.b < t_end ? q.h : min(length(a), length(b));
            float v_all = segment_visibility(a, b, near, slot, 2);
            if (v_all >= 0.0) {
                groups = 0;
                if (v_all != v_prev && n < MAX_EDGES) { cells[n] = G * BLOCK * BLOCK2; ++n; }
                v_prev = v_all;
                cs = cs_end;
                t_start = t_end;
            }
        }
        for (int g0 = 0; g0 < groups; ++g0) {
            int g = G * BLOCK2 + g0;
            int todo = BLOCK;
            if (sphere) {   // a group of BLOCK samples at once
                vec2 cs_end = vec2(cs.x * turn_group.x - cs.y * turn_group.y, cs.y * turn_group.x + cs.x * turn_group.y);
                float t_end = q.b + q.h * cs_end.y / max(cs_end.x, 1e-7);
                vec3 a = from_light + t_start * d, b = from_light + t_end * d;
                float near = q.b > t_start && q.b < t_end ? q.h : min(length(a), length(b));
                float v_group = segment_visibility(a, b, near, slot, 1);
                if (v_group >= 0.0) {
                    todo = 0;
                    if (v_group != v_prev && n < MAX_EDGES) { cells[n] = g * BLOCK; ++n; }
                    v_prev = v_group;
                    cs = cs_end;
                    t_start = t_end;
                }
            }
            for (int k = 0; k < todo; ++k) {
                cs = vec2(cs.x * turn.x - cs.y * turn.y, cs.y * turn.x + cs.x * turn.y);
                int sample_k = g * BLOCK + k + 1;
                float t = sphere ? q.b + q.h * cs.y / max(cs.x, 1e-7) : ua + float(sample_k) * cell;
                float v = sphere ? sample_visibility(cs, perpendicular, d, q.h, slot) : visibility(i, o + t * d);
                if (v != v_prev && n < MAX_EDGES) { cells[n] = sample_k - 1; ++n; }
                v_prev = v;
                t_start = t;
            }
        }
    }
    // 2. edges: changes alternate, so the visibility before edge e is v0 for even e
    float edge[MAX_EDGES];
    for (int e = 0; e < n; ++e) {
        float lo = ua + float(cells[e]) * cell, hi = lo + cell;
        float v_a = (e & 1) == 0 ? v0 : 1.0 - v0;
        for (int j = 0; j < halvings; ++j) {
            float um = 0.5 * (lo + hi);
            if (visible(i, o, d, q, um) == v_a) lo = um; else hi = um;
        }
        edge[e] = 0.5 * (lo + hi);
    }
    // 3. the lit intervals [bound(2j), bound(2j + 1)] of the list ua (when lit at ua), the edges,
    //    ub (when lit at ub)
    int first = v0 > 0.5 ? 1 : 0;
    int bounds = n + first + ((n & 1) == 0 ? first : 1 - first);
    vec3 sum = vec3(0.0);
    for (int j = 0; j < bounds / 2; ++j) {
        int a = 2 * j - first, b = 2 * j + 1 - first;
        float s = a < 0 ? ua : edge[a];
        float e = b < n ? edge[b] : ub;
        sum += integrate(i, o, d, ta, q, s, e, width, reach);
    }
    return jacobian * sum;
}

void main() {
    int index = int(gl_GlobalInvocationID.x);
    if (index >= pixel_count) return;
    ivec2 pixel = pixels[index];
    vec3 o, d;
    camera_ray(pixel, o, d);
    vec4 hit = texelFetch(gbuffer_position, pixel, 0);
    float t_hit = hit.w > 0.5 ? dot(hit.xyz - o, d) : 1e30;
    vec2 span = medium_span(o, d, t_hit);
    float D = max(span.y - span.x, 0.0);          // the view ray's length in the fog
    vec4 nm = texelFetch(gbuffer_normal, pixel, 0);
    Material m = materials[int(nm.w)];

    vec3 ambient = light_begin == 0 && D > 0.0 ? vec3(rho * L_m * (1.0 - exp(-sigma_t * D))) : vec3(0.0);
#ifdef AOVS
    int stride = 1 + 2 * (light_end - light_begin);
    radiance[index * stride] = vec4(ambient, exp(-sigma_t * D));
#endif
    vec3 L = ambient;
    for (int i = light_begin; i < light_end; ++i) {
        vec3 surface = vec3(0.0), fog = vec3(0.0);
        if (hit.w > 0.5) {
            float light_path;
            vec3 s = surface_term(i, hit.xyz, normalize(nm.xyz), -d, m, light_path);
            surface = lights[i].intensity_slot.rgb * s * exp(-sigma_t * (D + light_path));
        }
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
}
