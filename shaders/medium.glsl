// The fog box and light visibility. The fog is uniform, or with HEIGHT_FOG defined (usdfog/render, for
// a medium with a height falloff) height fog: sigma_t(x) = sigma_t density(x),
// density(x) = exp(-(up . x - h0) / H) (scene.Medium), or with GRID_FOG a density grid's
// trilinear density (sigma_t its scale, usdfog:density:scale). Everywhere a path's length meets sigma_t,
// height fog puts the path's integral of density instead (its optical depth per unit sigma_t), so
// exp(-sigma_t path) stays the transmittance and the callers are the same for both.

uniform bool has_medium;
uniform mat4 box_from_world;
uniform vec3 box_min;
uniform vec3 box_max;
uniform float sigma_t;
uniform float rho;
uniform float L_m;

uniform bool shadows;
uniform sampler2D shadow_atlas;   // 6 columns of square maps: a row per sphere light (its cube faces),
                                  // a row per six distant lights (render/shadows.py `atlas_cells`)
uniform int shadow_size;          // texels per face side

#ifdef HEIGHT_FOG
uniform vec3 up;                  // the stage's up axis, world unit vector
uniform float height_origin;      // h0, where density is 1
uniform float inverse_falloff;    // 1 / H

float density(vec3 x) {
    return exp(-(dot(x, up) - height_origin) * inverse_falloff);
}

// The integral of density along the segment a -> b, in closed form: with x = (h_b - h_a) / (2 H),
// |b - a| density(midpoint) sinh(x) / x (the series below |x| = 0.05, scene.SINHC_SERIES, where
// sinh cancels). Exact for any direction: the exponent is linear along a straight path.
float segment_depth(vec3 a, vec3 b) {
    float x = 0.5 * dot(b - a, up) * inverse_falloff;
    float x2 = x * x;
    float sinhc = abs(x) < 0.05 ? 1.0 + x2 / 6.0 + x2 * x2 / 120.0 : sinh(x) / x;
    return length(b - a) * density(0.5 * (a + b)) * sinhc;
}
#elif defined(GRID_FOG)
// A density grid (scene.DensityGrid): box space is the grid's index space, voxel centres at
// integer points, the voxels filling [box_min, box_max]; the texture holds them with texel
// (0, 0, 0) the voxel at box_min + 0.5. Trilinear between voxel centres, written out with
// texelFetch (full float weights on every GPU: hardware filtering interpolates with 8-bit
// fractions on some), clamped to the edge voxels in the outer half voxels, 0 outside the box.
uniform sampler3D density_grid;   // R32F, per scene unit (usdfog/render uploads the voxels x fastest)

float grid_at(vec3 b) {           // b: a box-space (index-space) point inside the box
    ivec3 n = textureSize(density_grid, 0);
    vec3 p = clamp(b - box_min - 0.5, vec3(0.0), vec3(n - 1));
    ivec3 i0 = min(ivec3(floor(p)), n - 1);
    ivec3 i1 = min(i0 + 1, n - 1);
    vec3 f = p - vec3(i0);
    float c00 = mix(texelFetch(density_grid, i0, 0).r, texelFetch(density_grid, ivec3(i1.x, i0.y, i0.z), 0).r, f.x);
    float c10 = mix(texelFetch(density_grid, ivec3(i0.x, i1.y, i0.z), 0).r, texelFetch(density_grid, ivec3(i1.x, i1.y, i0.z), 0).r, f.x);
    float c01 = mix(texelFetch(density_grid, ivec3(i0.x, i0.y, i1.z), 0).r, texelFetch(density_grid, ivec3(i1.x, i0.y, i1.z), 0).r, f.x);
    float c11 = mix(texelFetch(density_grid, ivec3(i0.x, i1.y, i1.z), 0).r, texelFetch(density_grid, i1, 0).r, f.x);
    return mix(mix(c00, c10, f.y), mix(c01, c11, f.y), f.z);
}

float density(vec3 x) {
    vec3 b = (box_from_world * vec4(x, 1.0)).xyz;
    if (any(lessThan(b, box_min)) || any(greaterThan(b, box_max))) return 0.0;
    return grid_at(b);
}

// The integral of density along a -> b (both inside the box): the midpoint rule with
// GRID_STEPS_PER_VOXEL nodes per voxel the segment crosses (its length in index space), at most
// GRID_MAX_STEPS (usdfog/render counts them in llvmpipe's loop budget). The trilinear density is
// smooth inside a voxel and continuous across its faces, so the rule's error falls as the
// square of the node spacing.
float segment_depth(vec3 a, vec3 b) {
    vec3 ab = (box_from_world * vec4(a, 1.0)).xyz;
    vec3 bb = (box_from_world * vec4(b, 1.0)).xyz;
    int n = clamp(int(ceil(length(bb - ab) * float(GRID_STEPS_PER_VOXEL))), 1, GRID_MAX_STEPS);
    float sum = 0.0;
    for (int k = 0; k < n; ++k)
        sum += grid_at(clamp(mix(ab, bb, (float(k) + 0.5) / float(n)), box_min, box_max));
    return sum * length(b - a) / float(n);
}
#else
float density(vec3 x) { return 1.0; }
float segment_depth(vec3 a, vec3 b) { return length(b - a); }
#endif
#if defined(HEIGHT_FOG) || defined(GRID_FOG)
#define VARYING_DENSITY 1       // sigma_t varies: paths take segment_depth, the integrand density(x)
#endif

// The fog path of the view ray o + s d (|d| = 1) from s = ta to s = t, both inside the box: its
// length, in height fog its integral of density.
float view_depth(vec3 o, vec3 d, float ta, float t) {
#ifdef VARYING_DENSITY
    return segment_depth(o + ta * d, o + t * d);
#else
    return t - ta;
#endif
}

// Parametric interval [enter, exit] of the line o + t d inside the box (empty when enter > exit).
// Affine maps keep the line parameter, so d need not be unit length in box space.
vec2 box_interval(vec3 o, vec3 d) {
    vec3 ob = (box_from_world * vec4(o, 1.0)).xyz;
    vec3 db = mat3(box_from_world) * d;
    vec3 s = vec3(greaterThanEqual(db, vec3(0.0))) * 2.0 - 1.0;
    vec3 inv = 1.0 / (s * max(abs(db), vec3(1e-20)));
    vec3 t0 = (box_min - ob) * inv;
    vec3 t1 = (box_max - ob) * inv;
    vec3 lo = min(t0, t1);
    vec3 hi = max(t0, t1);
    return vec2(max(max(lo.x, lo.y), lo.z), min(min(hi.x, hi.y), hi.z));
}

// Length of the segment a -> b that lies inside the fog box (in height fog its integral of density).
float length_in_box(vec3 a, vec3 b) {
    if (!has_medium) return 0.0;
    vec2 s = box_interval(a, b - a);
#ifdef VARYING_DENSITY
    float s0 = max(s.x, 0.0), s1 = min(s.y, 1.0);
    return s1 > s0 ? segment_depth(a + s0 * (b - a), a + s1 * (b - a)) : 0.0;
#else
    return max(min(s.y, 1.0) - max(s.x, 0.0), 0.0) * length(b - a);
#endif
}

// Length of the half-line a + s w (s >= 0, w unit) inside the fog box (in height fog its integral
// of density).
float ray_length_in_box(vec3 a, vec3 w) {
    if (!has_medium) return 0.0;
    vec2 s = box_interval(a, w);
#ifdef VARYING_DENSITY
    float s0 = max(s.x, 0.0);
    return s.y > s0 ? segment_depth(a + s0 * w, a + s.y * w) : 0.0;
#else
    return max(s.y - max(s.x, 0.0), 0.0);
#endif
}

// UsdLux.ShapingAPI: cone with smoothstep softness, and focus with its tint; and an area light's
// cell, the Lambertian cosine of its surface. frame.glsl built with SHAPING 0 (lights with neither)
// skips it at compile time.
vec3 shaping_factor(Light light, vec3 emission_dir) {
#ifdef SHAPING
#if SHAPING == 0
    return vec3(1.0);
#endif
#endif
    float lobe = light.lobe.w == LOBE_CELL ? max(dot(emission_dir, light.lobe.xyz), 0.0) : 1.0;
    if (light.shaping.w < 0.5) return vec3(lobe);
    float cos_off = dot(emission_dir, light.axis_radius.xyz);
    float theta = acos(clamp(cos_off, -1.0, 1.0));
    float cutoff = light.shaping.x;
    if (theta > cutoff) return vec3(0.0);
    float softness = clamp(light.shaping.y, 0.0, 1.0);
    float cone = softness > 0.0 ? 1.0 - smoothstep(cutoff * (1.0 - softness), cutoff, theta) : 1.0;
    vec3 focus = vec3(1.0);
    if (light.shaping.z > 0.0) {
        float f = pow(abs(cos_off), light.shaping.z);
        focus = mix(light.focus_tint.rgb, vec3(1.0), f);
    }
    return lobe * focus * cone;
}

// Cube-map visibility of the point at v from a sphere light whose maps are in atlas row `slot`.
float cube_visibility(vec3 v, int slot) {
    vec3 a = abs(v);
    int face = a.x >= a.y && a.x >= a.z ? (v.x >= 0.0 ? 0 : 1)
             : a.y >= a.z ? (v.y >= 0.0 ? 2 : 3) : (v.z >= 0.0 ? 4 : 5);
    // dot(v, FACE_FORWARD[face]), dot(v, FACE_RIGHT[face]), dot(v, FACE_UP[face]) written as
    // selects of v's components (the same values exactly): llvmpipe gathers a constant array
    // indexed per lane one lane at a time, nine times per lookup.
    float z = face == 0 ? v.x : face == 1 ? -v.x : face == 2 ? v.y : face == 3 ? -v.y : face == 4 ? v.z : -v.z;
    float r = face == 0 ? v.z : face == 1 ? -v.z : face == 4 ? -v.x : v.x;
    float w = face == 2 ? -v.z : face == 3 ? v.z : v.y;
    vec2 uv = vec2(r, w) / z * 0.5 + 0.5;
    ivec2 texel = ivec2(clamp(uv, 0.0, 0.999999) * float(shadow_size)) + ivec2(face, slot) * shadow_size;
    float depth = length(v);
    depth -= 2.0 * depth * (2.0 / float(shadow_size));
    return texelFetch(shadow_atlas, texel, 0).r >= depth ? 1.0 : 0.0;
}

// Shadow-map visibility of x from light i: 1 lit, 0 occluded. The bias covers one texel's
// depth spread at x's distance.
float visibility(int i, vec3 x) {
    int slot = int(lights[i].intensity_slot.w);
    if (!shadows || slot < 0) return 1.0;
    if (light_kind(i) == LIGHT_SPHERE) return cube_visibility(x - lights[i].position_kind.xyz, slot);
    float texel_tan = 2.0 / float(shadow_size);
    vec3 p = (lights[i].light_from_world * vec4(x, 1.0)).xyz;
    if (any(lessThan(p.xy, vec2(0.0))) || any(greaterThan(p.xy, vec2(1.0)))) return 1.0;
    ivec2 texel = ivec2(p.xy * 0.999999 * float(shadow_size)) + ivec2(slot % 6, slot / 6) * shadow_size;
    float depth = p.z - 2.0 * lights[i].axis_radius.w * texel_tan;  // w: the map's half width
    return texelFetch(shadow_atlas, texel, 0).r >= depth ? 1.0 : 0.0;
}
