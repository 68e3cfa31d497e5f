// What the march and the decomposition share: camera rays, the surface response to one light,
// and the in-scatter integrand at one quadrature node. Both passes call these same functions, so
// the decomposition reproduces the march exactly.

uniform sampler2D gbuffer_position;   // xyz, w 1 on a hit
uniform sampler2D gbuffer_normal;     // xyz, w material index
uniform mat4 world_from_camera;
uniform vec4 window;                  // x_min, x_max, y_min, y_max
uniform ivec2 resolution;
uniform bool orthographic;
uniform int light_count;
uniform int steps;
uniform float near_field;             // smallest light distance the 1/d^2 law is evaluated at,
                                      // for lights of zero radius

// Camera ray through the centre of `pixel`.
void camera_ray(ivec2 pixel, out vec3 o, out vec3 d) {
    vec2 uv = (vec2(pixel) + 0.5) / vec2(resolution);
    vec2 s = vec2(mix(window.x, window.y, uv.x), mix(window.w, window.z, uv.y));
    if (orthographic) {
        o = (world_from_camera * vec4(s, 0.0, 1.0)).xyz;
        d = normalize(mat3(world_from_camera) * vec3(0.0, 0.0, -1.0));
    } else {
        o = world_from_camera[3].xyz;
        d = normalize(mat3(world_from_camera) * vec3(s, -1.0));
    }
}

// The part of the ray inside the fog box, [ta, tb] (empty when tb <= ta), before a hit at t_hit.
vec2 medium_span(vec3 o, vec3 d, float t_hit) {
    if (!has_medium) return vec2(0.0);
    vec2 span = box_interval(o, d);
    return vec2(max(span.x, 0.0), min(span.y, t_hit));
}

// A pixel's view ray: origin and direction, the G-buffer's hit there and its distance (1e30 where
// none), and the fog's span on the ray before it. Every per-pixel program starts here.
void view_ray(ivec2 pixel, out vec3 o, out vec3 d, out vec4 hit, out float t_hit, out vec2 span) {
    camera_ray(pixel, o, d);
    hit = texelFetch(gbuffer_position, pixel, 0);
    t_hit = hit.w > 0.5 ? dot(hit.xyz - o, d) : 1e30;
    span = medium_span(o, d, t_hit);
}

// The view ray's fog path over its span: its length D, in height fog its integral of density (the
// optical depth per unit sigma_t that the transmittance and the ambient term take).
float span_depth(vec3 o, vec3 d, vec2 span) {
#ifdef VARYING_DENSITY
    return span.y > span.x ? view_depth(o, d, span.x, span.y) : 0.0;
#else
    return max(span.y - span.x, 0.0);
#endif
}

// GGX microfacet lobe of roughness a, UsdPreviewSurface's (scene.Material): D G / (4 cos_i cos_o)
// with Smith's separable masking-shadowing, as Mitsuba's roughconductor evaluates it.
float ggx_lobe(vec3 n, vec3 wi, vec3 wo, float a) {
    float ci = dot(n, wi), co = dot(n, wo);
    if (ci <= 0.0 || co <= 0.0) return 0.0;
    float a2 = a * a;
    float ch = dot(n, normalize(wi + wo));
    float t = ch * ch * (a2 - 1.0) + 1.0;
    float gi = 2.0 * ci / (ci + sqrt(a2 + (1.0 - a2) * ci * ci));
    float go = 2.0 * co / (co + sqrt(a2 + (1.0 - a2) * co * co));
    return a2 / (PI * t * t) * gi * go / (4.0 * ci * co);
}

// Lambert plus GGX (the thesis' Eq. 4.8 has Phong; path tracers render UsdPreviewSurface with GGX)
// for light i per unit of its intensity: f * E cos * V with 1/d^2 falloff and shadows.
// light_path: the light path's length in the fog.
vec3 surface_term(int i, vec3 x, vec3 n, vec3 wo, Material m, out float light_path) {
    if (dot(n, wo) < 0.0) n = -n;
    Light light = lights[i];
    vec3 wl;          // unit direction to the light
    vec3 E;           // irradiance per unit intensity on a surface facing the light
    float texel;      // world size of a shadow-map texel at x, for the normal offset
    if (light_kind(i) == LIGHT_SPHERE) {
        vec3 to_light = light.position_kind.xyz - x;
        float dist = max(length(to_light), max(light.axis_radius.w, near_field));
        wl = to_light / length(to_light);
        E = shaping_factor(light, -wl) / (dist * dist);
        light_path = length_in_box(x, light.position_kind.xyz);
        texel = 2.0 * dist / float(shadow_size);
    } else {
        wl = -light.axis_radius.xyz;
        E = vec3(1.0);
        light_path = ray_length_in_box(x, wl);
        texel = 2.0 * light.axis_radius.w / float(shadow_size);
    }
    float cos_l = dot(n, wl);
    if (cos_l <= 0.0) return vec3(0.0);
    float V = visibility(i, x + n * 1.5 * texel);
    vec3 f = m.kd.rgb / PI + m.ks_alpha.rgb * ggx_lobe(n, wl, wo, m.ks_alpha.w);
    return f * E * cos_l * V;
}

// What the view ray's end shows of light i, per unit intensity, before the fog: the surface it hits
// (surface_term), or where it meets no geometry a dome's direction (usdfog/emitters.py, LOBE_DOME)
// as the background, L / K = intensity / (4 pi), with no light path. march.glsl, decompose.glsl and
// frame.glsl all call this one.
vec3 view_term(int i, vec4 hit, vec4 nm, Material m, vec3 wo, out float light_path) {
    light_path = 0.0;
    return hit.w > 0.5 ? surface_term(i, hit.xyz, normalize(nm.xyz), wo, m, light_path)
                       : vec3(lights[i].lobe.w == LOBE_DOME ? INV_4PI : 0.0);
}

// In-scatter quadrature for light i over [ta, tb]: `steps` nodes with weights. For a sphere light
// the nodes are equally spaced in the angle seen from the light, t = b + h tan(theta), which cancels
// the 1/d^2 peak exactly (dt / d^2 = dtheta / h): the deterministic form of equiangular sampling.
// For a distant light they are equally spaced in t.
struct Nodes {
    float b;          // sphere: ray parameter closest to the light
    float h;          // sphere: distance of the ray from the light (clamped, see below)
    float start;      // theta_a (sphere) or ta (distant)
    float delta;      // node spacing in theta or t
    float weight;     // integration weight per node, times the phase function
};

Nodes nodes(int i, vec3 o, vec3 d, float ta, float tb) {
    Light light = lights[i];
    Nodes q;
    if (light_kind(i) == LIGHT_SPHERE) {
        vec3 p = light.position_kind.xyz;
        q.b = dot(p - o, d);
        // Rays through the lamp's sphere see its glow as if they grazed it: bright but finite.
        q.h = max(length(o + q.b * d - p), max(light.axis_radius.w, near_field));
        q.start = atan((ta - q.b) / q.h);
        q.delta = (atan((tb - q.b) / q.h) - q.start) / float(steps);
        q.weight = q.delta / q.h * INV_4PI;
    } else {
        q.b = 0.0;
        q.h = 0.0;
        q.start = ta;
        q.delta = (tb - ta) / float(steps);
        q.weight = q.delta * INV_4PI;
    }
    return q;
}

// The ray parameter t at quadrature coordinate u (theta for a sphere light, t for a distant one).
float node_t(int i, Nodes q, float u) {
    return light_kind(i) == LIGHT_SPHERE ? q.b + q.h * tan(u) : u;
}

// Where visibility changes between u_a (visibility v_a) and u_b: 4 halvings, to 1/16 of the span.
// Written out, not looped: llvmpipe counts every loop iteration of an invocation (usdfog/render).
#define HALVE { float um = 0.5 * (lo + hi); if (visibility(i, o + node_t(i, q, um) * d) == v_a) lo = um; else hi = um; }
float shadow_edge(int i, vec3 o, vec3 d, Nodes q, float u_a, float v_a, float u_b) {
    float lo = u_a, hi = u_b;
    HALVE HALVE HALVE HALVE
    return 0.5 * (lo + hi);
}

// Node k: the integrand's colour factor V * shaping (times the density there: sigma_s(x) / sigma_s
// in height fog), and the fog path length the light travels to the camera through it,
// (t - ta) + (the light path inside the box) (in height fog their integrals of density).
// V is the lit fraction of the node's cell, not the visibility at the node: visibility is a step
// along the ray, which the midpoint rule integrates only to half a cell, so a few pixels along
// every shadow edge would set the step count. It is looked up at the cell's ends instead (v_lo
// carries the lower end from node k - 1; k = 0 sets it), and where they differ the edge between
// them is found by bisection, to 1/32 of a cell: the same one lookup per node away from edges,
// 4 more at each, and about 20x less error at equal steps (tests/test_render_physics.py). A
// shadow thinner than a cell that neither end sees is missed, as the midpoint rule misses one
// between its nodes.
vec3 node(int i, vec3 o, vec3 d, float ta, Nodes q, int k, inout float v_lo, out float path) {
    Light light = lights[i];
    float u = q.start + (float(k) + 0.5) * q.delta;
    float t = node_t(i, q, u);
    vec3 x = o + t * d;
    float V = 1.0;
    if (shadows && light.intensity_slot.w >= 0.0) {
        float u_lo = u - 0.5 * q.delta, u_hi = u + 0.5 * q.delta;
        if (k == 0) v_lo = visibility(i, o + node_t(i, q, u_lo) * d);
        float v_hi = visibility(i, o + node_t(i, q, u_hi) * d);
        V = v_hi;
        if (v_lo != v_hi) {
            float edge = shadow_edge(i, o, d, q, u_lo, v_lo, u_hi);
            V = (v_lo > 0.5 ? edge - u_lo : u_hi - edge) / q.delta;
        }
        v_lo = v_hi;
    }
#ifdef VARYING_DENSITY
    V *= density(x);
#endif
    if (light_kind(i) == LIGHT_SPHERE) {
        vec3 to_x = x - light.position_kind.xyz;
        float dist = length(to_x);
#ifdef VARYING_DENSITY
        path = view_depth(o, d, ta, t) + length_in_box(x, light.position_kind.xyz);
#else
        path = (t - ta) + min(ray_length_in_box(x, -to_x / dist), dist);
#endif
        return V * shaping_factor(light, to_x / dist);
    }
    path = view_depth(o, d, ta, t) + ray_length_in_box(x, -light.axis_radius.xyz);
    return vec3(V);
}
