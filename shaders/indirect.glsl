// The indirect light at pixels (usdfog/indirect/model.py, which the fits' trials evaluate the same
// way on the CPU): the fog's in-scatter of the indirect fluence along the view ray,
//   rho sigma_t / (4 pi) sum_nodes dt exp(-sigma_t (t - t_fog)) phi(x(t)),
// midpoints at about two nodes per cell of the grid's part of the ray's fog span, and the diffuse
// reflection of the fog's light at the surface the ray meets, as light from every direction alike,
//   exp(-sigma_t D) (kd + ks A(mu_o)) / pi (phi_v / 4 + n . F_v / 2)(x + offset n),
// A the GGX lobe's directional albedo towards the eye (view_albedo),
// the fields read by trilinear interpolation of the cell values (clamped at the grid's edge cells).
//   record (pixel): vec4(in-scatter rgb, 0), vec4(surface rgb, 0)

#include "common.glsl"
#include "medium.glsl"
#include "raycast.glsl"

layout(local_size_x = 64) in;

// The GGX lobe's directional albedo (ks = 1) seen from cos theta_o mu: half-vectors at the midpoints
// of VIEW_NODES steps of its cdf and of the azimuth over [0, pi] (usdfog/indirect/glossy.py
// view_albedo, the same nodes).
const int VIEW_NODES = 16;
float view_albedo(float mu, float a) {
    mu = clamp(mu, 1e-4, 1.0);
    float a2 = max(a, 1e-4) * max(a, 1e-4);
    float s = sqrt(1.0 - mu * mu);
    float gi = 2.0 * mu / (mu + sqrt(a2 + (1.0 - a2) * mu * mu));
    float total = 0.0;
    for (int i = 0; i < VIEW_NODES; ++i) {
        float u = (float(i) + 0.5) / float(VIEW_NODES);
        float cos_h = 1.0 / sqrt(1.0 + a2 * u / (1.0 - u));
        float sin_h = sqrt(max(1.0 - cos_h * cos_h, 0.0));
        for (int j = 0; j < VIEW_NODES; ++j) {
            float ih = sin_h * cos(PI * (float(j) + 0.5) / float(VIEW_NODES)) * s + cos_h * mu;
            float o = 2.0 * ih * cos_h - mu;
            if (o > 0.0 && ih > 0.0) {
                o = max(o, 1e-12);
                total += gi * 2.0 * o / (o + sqrt(a2 + (1.0 - a2) * o * o)) * ih / (mu * cos_h);
            }
        }
    }
    return total / float(VIEW_NODES * VIEW_NODES);
}

layout(std430, binding = 0) readonly buffer Pixels { ivec2 pixels[]; };
layout(std430, binding = 3) writeonly buffer Radiance { vec4 radiance[]; };
layout(std430, binding = 4) readonly buffer Fields { vec4 fields[]; };   // per cell: phi, phi_v, F_v x, y, z (rgb)

uniform int pixel_count;
uniform mat4 grid_from_world;     // world -> the grid's index space (cell i spans [i, i + 1])
uniform ivec3 grid_shape;
uniform float spacing;            // the longest world edge of a cell
uniform float offset;             // world distance out from a surface at which it reads the grid
uniform int most_nodes;
// Point lights whose first scatterings near them are in closed form (usdfog/indirect/nearfield.py):
// the ray's part within core_reach of one adds, per order k, exp(-sigma_t (t - t_fog)) [phi_k - its
// trilinear interpolation from the cell centres], phi_k(r) = (its table at r) / r, times core_weight.
const int MAX_CORES = 16;         // nearfield.MAX_CORES
const int ORDERS = 5;             // nearfield.ORDERS
const int CORE_TABLE = 96;        // nearfield.TABLE
const int CORE_NODES = 48;        // nearfield.VIEW_NODES
layout(std430, binding = 5) readonly buffer CoreTables { float core_tables[]; };   // [core][order][CORE_TABLE]:
                                                                                  // r phi_k(r), radii even over [0, core_span]
uniform int core_count;
uniform vec4 core_position[MAX_CORES];
uniform vec4 core_weight[MAX_CORES * ORDERS];   // rgb: rho^(k + 2) sigma_t / (4 pi) times the light's intensity
uniform float core_span;
uniform float core_reach;
uniform mat4 world_from_grid;

const int FIELDS = 5;

// Field `f` (0 phi, 1 phi_v, 2-4 F_v) at world point x.
vec3 field(int f, vec3 x) {
    vec3 u = clamp((grid_from_world * vec4(x, 1.0)).xyz - 0.5, vec3(0.0), vec3(grid_shape - 1));
    ivec3 low = min(ivec3(u), max(grid_shape - 2, ivec3(0)));
    vec3 t = mix(vec3(0.0), u - vec3(low), greaterThan(grid_shape, ivec3(1)));
    ivec3 high = min(low + 1, grid_shape - 1);
    vec3 sum = vec3(0.0);
    for (int c = 0; c < 8; ++c) {
        ivec3 pick = ivec3(c >> 2, (c >> 1) & 1, c & 1);
        ivec3 cell = low + pick * (high - low);
        vec3 w = mix(1.0 - t, t, vec3(pick));
        int at = (cell.x * grid_shape.y + cell.y) * grid_shape.z + cell.z;
        sum += w.x * w.y * w.z * fields[FIELDS * at + f].rgb;
    }
    return sum;
}

float core_fluence(int table, float r) {
    float u = clamp(r / core_span, 0.0, 1.0) * float(CORE_TABLE - 1);
    int i = min(int(u), CORE_TABLE - 2);
    int at = table * CORE_TABLE + i;
    float f = mix(core_tables[at], core_tables[at + 1], u - float(i));
    return f / max(r, 1e-6 * core_reach);
}

// The table's phi_k of the core at p interpolated as the grid holds it: from its 8 cell centres around x.
float core_cells(int table, vec3 p, vec3 x) {
    vec3 u = clamp((grid_from_world * vec4(x, 1.0)).xyz - 0.5, vec3(0.0), vec3(grid_shape - 1));
    ivec3 low = min(ivec3(u), max(grid_shape - 2, ivec3(0)));
    vec3 t = mix(vec3(0.0), u - vec3(low), greaterThan(grid_shape, ivec3(1)));
    ivec3 high = min(low + 1, grid_shape - 1);
    float sum = 0.0;
    for (int c = 0; c < 8; ++c) {
        ivec3 pick = ivec3(c >> 2, (c >> 1) & 1, c & 1);
        ivec3 cell = low + pick * (high - low);
        vec3 w = mix(1.0 - t, t, vec3(pick));
        vec3 centre = (world_from_grid * vec4(vec3(cell) + 0.5, 1.0)).xyz;
        sum += w.x * w.y * w.z * core_fluence(table, length(centre - p));
    }
    return sum;
}

// The cores' correction along o + t d over [t0, t1] (the fog starting at t_fog).
vec3 cores(vec3 o, vec3 d, float t0, float t1, float t_fog) {
    vec3 total = vec3(0.0);
    for (int k = 0; k < core_count; ++k) {
        vec3 p = core_position[k].xyz;
        float b = dot(p - o, d);
        float h = length(o + b * d - p);
        float half_chord = sqrt(max(core_reach * core_reach - h * h, 0.0));
        float a = max(t0, b - half_chord), c = min(t1, b + half_chord);
        if (!(c > a && h < core_reach)) continue;
        float hh = max(h, 1e-6 * core_reach);
        float lo = atan((a - b) / hh), hi = atan((c - b) / hh);
        float sum[ORDERS];
        for (int j = 0; j < ORDERS; ++j) sum[j] = 0.0;
        for (int n = 0; n < CORE_NODES; ++n) {
            float theta = lo + (hi - lo) * (float(n) + 0.5) / float(CORE_NODES);
            float t = b + hh * tan(theta);
            float dt = hh * (hi - lo) / float(CORE_NODES) / (cos(theta) * cos(theta));
            vec3 x = o + t * d;
            float decay = dt * exp(-sigma_t * (t - t_fog));
            for (int j = 0; j < ORDERS; ++j)
                sum[j] += decay * (core_fluence(k * ORDERS + j, length(x - p)) - core_cells(k * ORDERS + j, p, x));
        }
        for (int j = 0; j < ORDERS; ++j) total += core_weight[k * ORDERS + j].rgb * sum[j];
    }
    return total;
}

// The ray's parameter interval inside the grid's box (grid index space is an affine image of the world).
vec2 grid_interval(vec3 o, vec3 d) {
    vec3 og = (grid_from_world * vec4(o, 1.0)).xyz;
    vec3 dg = mat3(grid_from_world) * d;
    vec3 s = vec3(greaterThanEqual(dg, vec3(0.0))) * 2.0 - 1.0;
    vec3 inv = 1.0 / (s * max(abs(dg), vec3(1e-20)));
    vec3 t0 = (vec3(0.0) - og) * inv;
    vec3 t1 = (vec3(grid_shape) - og) * inv;
    vec3 lo = min(t0, t1), hi = max(t0, t1);
    return vec2(max(max(max(lo.x, lo.y), lo.z), 0.0), min(min(hi.x, hi.y), hi.z));
}

void main() {
    int index = int(gl_GlobalInvocationID.x);
    if (index >= pixel_count) return;
    ivec2 pixel = pixels[index];
    vec3 o, d;
    vec4 hit;
    float t_hit;
    vec2 span;
    view_ray(pixel, o, d, hit, t_hit, span);
    vec2 g = grid_interval(o, d);
    float t0 = max(span.x, g.x), t1 = min(span.y, g.y);
    vec3 view = vec3(0.0);
    if (t1 > t0) {
        int count = int(clamp(ceil(2.0 * (t1 - t0) / spacing), 1.0, float(most_nodes)));
        float dt = (t1 - t0) / float(count);
        for (int k = 0; k < count; ++k) {
            float t = t0 + (float(k) + 0.5) * dt;
            view += dt * exp(-sigma_t * (t - span.x)) * field(0, o + t * d);
        }
        view *= rho * sigma_t * INV_4PI;
        view += cores(o, d, t0, t1, span.x);
    }
    vec3 surface = vec3(0.0);
    if (hit.w > 0.5 && t_hit > 0.0) {
        vec4 nm = texelFetch(gbuffer_normal, pixel, 0);
        vec3 n = normalize(nm.xyz);
        if (dot(n, d) > 0.0) n = -n;
        vec3 x = hit.xyz + offset * n;
        vec3 E = 0.25 * field(1, x) + 0.5 * (n.x * field(2, x) + n.y * field(3, x) + n.z * field(4, x));
        float D = max(min(t_hit, span.y) - span.x, 0.0);
        Material m = materials[int(nm.w)];
        vec3 albedo = m.kd.rgb + m.ks_alpha.rgb * view_albedo(dot(n, -d), m.ks_alpha.w);
        surface = exp(-sigma_t * D) * albedo / PI * E;
    }
    radiance[2 * index] = vec4(view, 0.0);
    radiance[2 * index + 1] = vec4(surface, 0.0);
}
