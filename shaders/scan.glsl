// Where a light's visibility changes along a camera ray, for frame.glsl's lit intervals (built
// with SCAN 1, for lights with something in their shadow maps in front of the fog, usdfog/render).
// Needs common.glsl, medium.glsl and raycast.glsl.
//
// llvmpipe runs every instruction of a loop body for all its SIMD lanes, whatever the branches
// say, and stops a loop only when no lane wants another iteration. So the walk is a few nested
// loops whose every iteration does the same work, one step, and lanes that are done sooner only
// wait.
//
// Built with EXACT 1 (every light but a dome's directions, render/quadrature.py `LightPath.coarse`), the scan
// finds the visibility of the shadow-map lookup (medium.glsl `visibility`) exactly: every texel the
// ray's shadow-map image crosses is looked at or bounded, so no occluder is stepped over however thin:
//   1. stretches: the span in `scan` equal cells (in raycast.glsl's u), looked at as stretches of
//      BLOCK * BLOCK2 cells, of BLOCK cells where those cannot tell, and of single cells where
//      those cannot tell. A stretch is decided lit or shadowed where the nearest and the farthest
//      occluder of the shadow-map texels around its whole image (`Bounds`, a min/max pyramid of
//      the atlas) say that every point of it is (stretch_test); else it is undecided. A decided
//      stretch has no edge inside: visibility changes only in undecided ones, and at their ends.
//   2. walks: an undecided single cell is walked texel by texel (walk_step): in each texel its
//      image crosses, the lit part of the ray is where the distance from the light (or the depth
//      along a distant light's axis) is below what the texel holds, found in closed form, and the
//      edges are where a texel's lit part begins or ends. So the edges are the lookup's own, to
//      float precision, with no bisection.
// Built with EXACT 0 (a dome's directions: COARSE_SCAN, whose shadows stand for a cell of the sky),
// the scan looks up visibility at the ends of `scan` equal cells and halves each cell whose ends
// differ `halvings` times: a shadow thinner than a cell can be missed there.

// usdfog/render defines MAX_EDGES (COARSE_EDGES with EXACT 0), EXACT, BOUND_LEVELS (the mip levels of shadow_bounds) and
// BLOCK_SHIFT, BLOCK2_SHIFT (log2 of the cells per group and groups per coarse group).
const int BLOCK = 1 << BLOCK_SHIFT;
const int BLOCK2 = 1 << BLOCK2_SHIFT;
const float FAR_AWAY = 3.0e38;
#ifndef LEAST_COARSE
#define LEAST_COARSE 1
#define LEAST_GROUP 1
#define LEAST_CELL 1
#endif

// Built with SCAN 0 (lights with nothing in their shadow maps in front of the fog) the program has
// no edges: none of what follows is compiled, and the host binds no scratch buffers.
#if SCAN

uniform int scan;                  // equal cells across the ray's span in the fog
uniform int halvings;              // bisection steps per shadow edge (EXACT 0)
uniform int walk;                  // the most texels a cell's image crosses (render/quadrature.py `walk_steps`)
// render/shadows.py `bounds_pyramid`: level m of the pyramid holds, per block of 2^(m+1) x 2^(m+1) texels of
// the atlas, the nearest (x) and farthest (y) occluder over the 2 x 2 blocks from it on (x and y
// up); the levels lie side by side in a grid bounds_width wide, level m from column
// bounds_width - bounds_width / 2^m, stored in tiles of 8 x 8.
layout(std430, binding = 4) readonly buffer Bounds { vec2 bounds[]; };
uniform int bounds_width;

vec2 bound_at(ivec2 cell) {
    return bounds[(((cell.y >> 3) * (bounds_width >> 3) + (cell.x >> 3)) << 6) + ((cell.y & 7) << 3) + (cell.x & 7)];
}

// The cube-map texel of v (from the light) within its face, and the face: cube_visibility's
// lookup with one division (the major component's reciprocal) and selects by the major axis.
ivec2 face_texel(vec3 v, out int face) {
    vec3 a = abs(v);
    bool x_major = a.x >= a.y && a.x >= a.z, y_major = !x_major && a.y >= a.z;
    float inv = 1.0 / (x_major ? v.x : y_major ? v.y : v.z), inv_abs = abs(inv);
    face = x_major ? (v.x >= 0.0 ? 0 : 1) : y_major ? (v.y >= 0.0 ? 2 : 3) : (v.z >= 0.0 ? 4 : 5);
    vec2 uv = x_major ? vec2(v.z * inv, v.y * inv_abs) : y_major ? vec2(v.x * inv_abs, -v.z * inv)
                                                           : vec2(-v.x * inv, v.y * inv_abs);
    return ivec2(clamp(uv * 0.5 + 0.5, 0.0, 0.999999) * float(shadow_size));
}

float keep_bias() {    // cube_visibility's depth bias, as a factor on the distance
    return 1.0 - 2.0 * (2.0 / float(shadow_size));
}

// A ray's edges (at most MAX_EDGES per light, the lights one after another) in a scratch buffer of
// MAX_EDGES floats per invocation, not a local array: llvmpipe keeps an array it indexes per lane
// in registers as a ladder of selects at every write, and a few writes in nested loops then slowed
// the whole scan about 4x.
layout(std430, binding = 5) buffer Edges { float edges[]; };
#define EDGE(e) edges[int(gl_GlobalInvocationID.x) * MAX_EDGES + (e)]
// and the undecided cells of a coarse group (their t at both ends), BLOCK * BLOCK2 per invocation
layout(std430, binding = 6) buffer Pending { vec2 pending[]; };
#define PENDING(c) pending[int(gl_GlobalInvocationID.x) * (BLOCK * BLOCK2) + (c)]
// per light of the table, the rays whose scan found more edges than it keeps (MAX_EDGES, COARSE_EDGES)
// and dropped the rest: past the last kept edge the ray keeps the visibility there, and the host says so
// (usdfog/render `FrameStats.overflows`)
layout(std430, binding = 7) buffer Overflows { uint overflows[]; };

vec2 turn_by(vec2 cs, vec2 turn) {   // (cos, sin) of u + du from those of u and du
    return vec2(cs.x * turn.x - cs.y * turn.y, cs.y * turn.x + cs.x * turn.y);
}

#if EXACT
// What the scan knows of light i along the ray o + t d: for a sphere light, the ray from the light
// (from_light = o - light), its closest point b, the square of its true distance h2 there (not
// raycast.glsl's h, which is clamped to the light's radius) and the h the scan's angle is measured
// with (t = b + hs tan(theta): hs is the true h, clamped to near_field only, so that a cell subtends
// at most its angle at the light, render/quadrature.py `walk_steps`); for a distant light, the ray in the
// map's coordinates, p0 + t dp (x, y in [0, 1] across the map, z the depth along the axis), and the
// lookup's depth bias. corner: the light's first atlas texel.
struct ScanRay { vec3 from_light; vec3 d; float b; float h2; float h; float hs; vec3 p0; vec3 dp; float bias; ivec2 corner; };

// A point of the ray as the scan sees it.
struct ScanPoint {
    vec2 cs;      // (cos, sin) of u (sphere lights)
    float t;      // its ray parameter
    float depth;  // what the map's value is compared with: the distance from the light, or the depth
    ivec2 texel;  // its atlas texel
    int face;     // its cube face (sphere lights), -1 off a distant light's map
};

// The map's verdict on a depth: lit where the texel's occluder is no nearer than this.
float threshold(float depth, ScanRay r) {
#if LIGHT_KIND == 0
    return depth * keep_bias();
#else
    return depth - r.bias;
#endif
}

ScanPoint scan_point(vec2 cs, float t, ScanRay r) {
    ScanPoint p;
    p.cs = cs;
    p.t = t;
#if LIGHT_KIND == 0
    vec3 v = r.from_light + t * r.d;
    p.depth = length(v);
    p.texel = face_texel(v, p.face) + ivec2(p.face, 0) * shadow_size + r.corner;
#else
    vec3 m = r.p0 + t * r.dp;
    bool on_map = all(greaterThanEqual(m.xy, vec2(0.0))) && all(lessThanEqual(m.xy, vec2(1.0)));
    p.depth = m.z;
    p.face = on_map ? 0 : -1;
    p.texel = ivec2(clamp(m.xy, 0.0, 1.0) * 0.999999 * float(shadow_size)) + r.corner;
#endif
    return p;
}

// The point at scan coordinate u (sphere lights: the angle theta, of its (cos, sin); distant lights: u = t).
ScanPoint point_at(vec2 cs, float u, ScanRay r) {
#if LIGHT_KIND == 0
    return scan_point(cs, r.b + r.hs * cs.y / max(cs.x, 1e-7), r);
#else
    return scan_point(cs, u, r);
#endif
}

// 1 where every point of the stretch from a to b is lit, 0 where every one is shadowed, -1 where
// the bounds cannot tell. Within one face (or a distant light's map) the stretch's image is a
// straight line (a gnomonic or orthographic projection of a segment), inside the box of its end
// texels; a box whose sides span fewer than 2^L texels lies in the 2 x 2 blocks of 2^L texels from
// the block of its lowest corner on, which the pyramid's level L - 1 bounds with one lookup (as
// tight as four lookups of the blocks the box's corners fall in where it straddles both ways;
// 3 x 3 blocks around its midpoint's decided far fewer cells).
float stretch_test(ScanPoint a, ScanPoint b, ScanRay r, int least) {
    ivec2 lo = min(a.texel, b.texel), hi = max(a.texel, b.texel);
    int spread = max(hi.x - lo.x, hi.y - lo.y);
    int level = clamp(findMSB(spread) + 1, least, BOUND_LEVELS);
    ivec2 first = ivec2(bounds_width - (bounds_width >> (level - 1)), 0);
    ivec2 b0 = (lo >> level) + first;
    vec2 occluders = bound_at(b0);
#if LIGHT_KIND == 0
    // the nearest point of the stretch to the light: its closest point b where it lies inside
    float near = r.b > a.t && r.b < b.t ? r.h : min(a.depth, b.depth);
#else
    float near = min(a.depth, b.depth);
#endif
    float far = max(a.depth, b.depth);
    bool within = a.face == b.face && a.face >= 0 && spread < (1 << BOUND_LEVELS);
    return !within ? -1.0 : occluders.x >= threshold(far, r) ? 1.0 : occluders.y < threshold(near, r) ? 0.0 : -1.0;
}

// The shadow-map lookup at p, as medium.glsl's `visibility` (off a distant light's map: lit).
bool lit_at(ScanPoint p, ScanRay r) {
    return p.face < 0 || texelFetch(shadow_atlas, p.texel, 0).r >= threshold(p.depth, r);
}

// A change of visibility to v at t: an edge (kept as t until the scan ends), where visibility was
// not v already. A macro, not a function: an array argument is copied in and out.
// An edge past MAX_EDGES is dropped (with the changes of visibility after it): `dropped` says so.
#define CHANGE_TO(v, t) { float v_ = (v); if (v_ != v_prev) { if (n < MAX_EDGES) { EDGE(n) = (t); ++n; } else dropped = true; } v_prev = v_; }

// The piece of a walk step: the ray from the step's start to t1 lies in one texel, and is lit
// over [a, b] of it when `lit`, shadowed elsewhere.
struct Piece { float t1; float a; float b; bool lit; };

// One step of a walk: the piece of the ray from t0 in the texel that its point just after t0 falls
// in, to where the ray's image leaves that texel (or t_end): its edges appended. Returns the
// piece's end. Each texel's boundaries are planes through the light (sphere lights: a cube face's
// texel columns at s = r / z, rows at w / z) or through the map's texel lines (distant lights), and
// the ray crosses each where a linear function of t changes sign; the lit part of the piece is
// where the distance from the light is at most the texel's occluder distance / keep_bias(), an
// interval around b (|t - b| <= sqrt(R^2 - h^2)), or where the depth is at most the texel's plus the
// bias, a half-line.
// `last` is the texel (and face) of the step before: the crossing that ended it, solved in floats,
// can fall a few ulps short of where the texel's own lookup changes, and the point just after it
// then is still in that texel; a step that finds the texel it has left looks again 64 times
// farther on (the piece it passes over is that much shorter than the cell), so that it never takes
// the texel it has left for the rest of the next one.
Piece walk_step(float t0, float t_end, float eps, ScanRay r, int i, inout ivec3 last) {
    float ta = t0 + eps;
    float texel_side = 2.0 / float(shadow_size);
#if LIGHT_KIND == 0
    int slot = int(lights[i].intensity_slot.w);
    vec3 v = r.from_light + ta * r.d;
    int face;
    ivec2 texel = face_texel(v, face);
    if (ivec3(texel, face) == last) {
        ta = t0 + 64.0 * eps;
        v = r.from_light + ta * r.d;
        texel = face_texel(v, face);
    }
    last = ivec3(texel, face);
    float occluder = texelFetch(shadow_atlas, texel + ivec2(face, slot) * shadow_size, 0).r;
    // the face's (right, up, forward) components, as cube_visibility selects them, of the ray's
    // origin from the light (f) and of its direction (g)
    vec3 f = r.from_light, g = r.d;
    vec3 F = face == 0 ? vec3(f.z, f.y, f.x) : face == 1 ? vec3(-f.z, f.y, -f.x) : face == 2 ? vec3(f.x, -f.z, f.y)
           : face == 3 ? vec3(f.x, f.z, -f.y) : face == 4 ? vec3(-f.x, f.y, f.z) : vec3(f.x, f.y, -f.z);
    vec3 G = face == 0 ? vec3(g.z, g.y, g.x) : face == 1 ? vec3(-g.z, g.y, -g.x) : face == 2 ? vec3(g.x, -g.z, g.y)
           : face == 3 ? vec3(g.x, g.z, -g.y) : face == 4 ? vec3(-g.x, g.y, g.z) : vec3(g.x, g.y, -g.z);
    // s = (F.x + t G.x) / (F.z + t G.z) moves one way across a face: the sign of G.x F.z - F.x G.z
    vec2 motion = vec2(G.x * F.z - F.x * G.z, G.y * F.z - F.y * G.z);
    vec2 side = (vec2(texel) + step(0.0, motion)) * texel_side - 1.0;       // the boundary it moves to
    vec2 num = side * F.z - F.xy, den = G.xy - side * G.z;
    vec2 cross_t = vec2(motion.x != 0.0 && den.x != 0.0 ? num.x / den.x : FAR_AWAY,
                        motion.y != 0.0 && den.y != 0.0 ? num.y / den.y : FAR_AWAY);
    cross_t = mix(cross_t, vec2(FAR_AWAY), lessThan(cross_t, vec2(t0)));   // not behind (float fuzz aside)
    float t1 = min(min(cross_t.x, cross_t.y), t_end);
    // lit where (t - b)^2 + h^2 <= R^2
    float R = occluder / keep_bias();
    float reach2 = R * R - r.h2;
    float half_lit = reach2 >= 0.0 ? sqrt(reach2) : -1.0;
    float lit_a = r.b - half_lit, lit_b = r.b + half_lit;
#else
    int slot = int(lights[i].intensity_slot.w);
    vec3 m = r.p0 + ta * r.dp;
    float scale = 0.999999 * float(shadow_size);
    ivec2 texel = ivec2(floor(m.xy * scale));
    if (ivec3(texel, 0) == last) {
        ta = t0 + 64.0 * eps;
        m = r.p0 + ta * r.dp;
        texel = ivec2(floor(m.xy * scale));
    }
    last = ivec3(texel, 0);
    bool on_map = all(greaterThanEqual(m.xy, vec2(0.0))) && all(lessThanEqual(m.xy, vec2(1.0)));
    ivec2 inside = clamp(texel, ivec2(0), ivec2(shadow_size - 1));
    float occluder = on_map ? texelFetch(shadow_atlas, inside + r.corner, 0).r : FAR_AWAY;
    vec2 side = (vec2(texel) + step(0.0, r.dp.xy)) / scale;
    vec2 cross_t = vec2(r.dp.x != 0.0 ? (side.x - r.p0.x) / r.dp.x : FAR_AWAY,
                        r.dp.y != 0.0 ? (side.y - r.p0.y) / r.dp.y : FAR_AWAY);
    cross_t = mix(cross_t, vec2(FAR_AWAY), lessThan(cross_t, vec2(t0)));
    float t1 = min(min(cross_t.x, cross_t.y), t_end);
    // lit where p0.z + t dp.z <= occluder + bias
    float limit = occluder == FAR_AWAY ? FAR_AWAY : occluder + r.bias;
    float at = r.dp.z != 0.0 ? (limit - r.p0.z) / r.dp.z : (r.p0.z <= limit ? FAR_AWAY : -FAR_AWAY);
    float lit_a = r.dp.z > 0.0 ? -FAR_AWAY : at, lit_b = r.dp.z > 0.0 ? at : FAR_AWAY;
    if (r.dp.z == 0.0) { lit_a = -FAR_AWAY; lit_b = at; }
#endif
    // the piece [t0, t1]: shadowed before lit_a, lit up to lit_b, shadowed after
    Piece piece;
    piece.t1 = max(t1, ta);
    piece.a = clamp(lit_a, t0, piece.t1);
    piece.b = clamp(lit_b, t0, piece.t1);
    piece.lit = lit_b >= lit_a && piece.b > piece.a;
    return piece;
}

ScanRay scan_ray(int i, vec3 o, vec3 d, Nodes q) {
    ScanRay r;
    int slot = int(lights[i].intensity_slot.w);
    r.d = d;
#if LIGHT_KIND == 0
    r.from_light = o - lights[i].position_kind.xyz;
    r.b = q.b;
    r.h2 = dot(r.from_light, r.from_light) - q.b * q.b;
    r.h = sqrt(max(r.h2, 0.0));
    r.hs = max(r.h, near_field);
    r.corner = ivec2(0, slot) * shadow_size;
#else
    mat4 m = lights[i].light_from_world;
    r.p0 = (m * vec4(o, 1.0)).xyz;
    r.dp = mat3(m) * d;
    r.bias = 2.0 * lights[i].axis_radius.w * (2.0 / float(shadow_size));
    r.corner = ivec2(slot % 6, slot / 6) * shadow_size;
#endif
    return r;
}
#endif

// The shadow edges of light i along o + t d over [ua, ub] (raycast.glsl's u), at most MAX_EDGES:
// their u in `edge`, their count returned, and the visibility at ua in v0 (edges alternate from it).
// Built with SCAN_STATS (benchmarks/render_speed.py, where the scan's time goes), frame.glsl writes,
// in place of the radiance, what the scan did summed over the pixel's lights:
#ifdef SCAN_STATS
vec4 scan_stats = vec4(0.0);   // groups looked at, cells looked at, walk steps, edges
#define STAT(k) scan_stats[k] += 1.0;
#else
#define STAT(k)
#endif
int scan_edges(int i, vec3 o, vec3 d, Nodes q, float ua, float ub, out float v0) {
    int n = 0;
    bool dropped = false;
#if EXACT
    ScanRay r = scan_ray(i, o, d, q);
#if LIGHT_KIND == 0
    // the span in the angle at the light (raycast.glsl's u is that angle only where h is not clamped)
    float sa = atan((node_t(i, q, ua) - r.b) / r.hs), sb = atan((node_t(i, q, ub) - r.b) / r.hs);
#else
    float sa = ua, sb = ub;
#endif
    float cell = (sb - sa) / float(scan);
    // Every position follows from the loop counters alone, not from what a lookup said: the lookups
    // of a loop do not wait for one another (llvmpipe runs each loop for its slowest SIMD lane, with
    // masks, so a walk whose next step depends on the last lookup waits on memory). Sphere lights
    // step (cos, sin) of u by the loop's own turn (no tan per point); distant lights step t.
    vec2 turn1 = vec2(cos(cell), sin(cell));
    vec2 turn_group = vec2(cos(float(BLOCK) * cell), sin(float(BLOCK) * cell));
    vec2 turn_coarse = vec2(cos(float(BLOCK * BLOCK2) * cell), sin(float(BLOCK * BLOCK2) * cell));
    ScanPoint p0 = point_at(vec2(cos(sa), sin(sa)), sa, r);
    // the visibility at the start by the scan's own lookup (the stretches after it agree with it)
    v0 = lit_at(p0, r) ? 1.0 : 0.0;
    float v_prev = v0;
    for (int G = 0; G < scan / (BLOCK * BLOCK2); ++G) {
        float u0 = sa + float(G * BLOCK * BLOCK2) * cell;
        ScanPoint p1 = G == scan / (BLOCK * BLOCK2) - 1 ? point_at(vec2(cos(sb), sin(sb)), sb, r)
                                                         : point_at(turn_by(p0.cs, turn_coarse), u0 + float(BLOCK * BLOCK2) * cell, r);
        // 1. the coarse group's undecided cells, in order (a decided stretch needs nothing: its
        //    visibility is that at the end of the undecided cell before it, or v0)
        int undecided = 0;
        uint ends_lit0 = 0u, ends_lit1 = 0u;   // bit c: the lookup at undecided cell c's end says lit
        ScanPoint pg = p0;
        // (each loop's count decided once, before it: a loop's condition is evaluated at every
        // iteration)
        int groups = stretch_test(p0, p1, r, LEAST_COARSE) >= 0.0 ? 0 : BLOCK2;
        for (int g = 0; g < groups; ++g) {
            float ug = u0 + float(g * BLOCK) * cell;
            STAT(0)
            ScanPoint ph = g == BLOCK2 - 1 ? p1 : point_at(turn_by(pg.cs, turn_group), ug + float(BLOCK) * cell, r);
            ScanPoint pk = pg;
            int cells = stretch_test(pg, ph, r, LEAST_GROUP) >= 0.0 ? 0 : BLOCK;
            for (int k = 0; k < cells; ++k) {
                STAT(1)
                ScanPoint pl = k == BLOCK - 1 ? ph : point_at(turn_by(pk.cs, turn1), ug + float(k + 1) * cell, r);
                if (stretch_test(pk, pl, r, LEAST_CELL) < 0.0) {
                    PENDING(undecided) = vec2(pk.t, pl.t);
                    uint bit = lit_at(pl, r) ? 1u << (undecided & 31) : 0u;
                    if (undecided < 32) ends_lit0 |= bit; else ends_lit1 |= bit;
                    ++undecided;
                }
                pk = pl;
            }
            pg = ph;
        }
        // 2. each undecided cell walked texel by texel, each step a little past the last piece's end
        //    (1e-4 of the cell: a piece shorter than that is taken with the next)
        for (int c = 0; c < undecided; ++c) {
            vec2 span = PENDING(c);
            float t = span.x, eps = max(1e-4 * (span.y - span.x), 2e-7 * abs(span.x));
            ivec3 last = ivec3(-1, -1, -2);
            for (int s = 0; s < walk && t < span.y; ++s) {
                STAT(2)
                Piece piece = walk_step(t, span.y, eps, r, i, last);
                CHANGE_TO(piece.lit && piece.a <= t ? 1.0 : 0.0, t)
                if (piece.lit && piece.a > t) CHANGE_TO(1.0, piece.a)
                if (piece.lit && piece.b < piece.t1) CHANGE_TO(0.0, piece.b)
                t = piece.t1;
            }
            // The visibility after the cell is its end's lookup, as the stretches after it see it
            // (the walk's texel crossings and the points' texels can disagree by a float's rounding
            // about a crossing at a cell's end: a decided stretch after it then says otherwise than
            // the walk's last piece, and the change must be here). And a walk longer than `walk`
            // (a ray within near_field of the light, where a cell can subtend more than its angle)
            // leaves the rest of its cell to that lookup.
            CHANGE_TO(((c < 32 ? ends_lit0 >> c : ends_lit1 >> (c - 32)) & 1u) != 0u ? 1.0 : 0.0, min(t, span.y))
        }
        p0 = p1;
    }
#ifdef SCAN_STATS
    scan_stats.w += float(n);
#endif
#if LIGHT_KIND == 0
    for (int e = 0; e < n; ++e) EDGE(e) = atan((EDGE(e) - q.b) / q.h);   // the edges' t as u
#endif
#else
    v0 = visibility(i, o + node_t(i, q, ua) * d);
    float v_prev = v0;
    float cell = (ub - ua) / float(scan);
    int cells[COARSE_EDGES];
    for (int k = 0; k < scan; ++k) {
        float v = visibility(i, o + node_t(i, q, ua + float(k + 1) * cell) * d);
        if (v != v_prev) { if (n < COARSE_EDGES) { cells[n] = k; ++n; } else dropped = true; }
        v_prev = v;
    }
    for (int e = 0; e < n; ++e) {
        float lo = ua + float(cells[e]) * cell, hi = lo + cell;
        float v_a = (e & 1) == 0 ? v0 : 1.0 - v0;
        for (int j = 0; j < halvings; ++j) {
            float um = 0.5 * (lo + hi);
            if (visibility(i, o + node_t(i, q, um) * d) == v_a) lo = um; else hi = um;
        }
        EDGE(e) = 0.5 * (lo + hi);
    }
#endif
    if (dropped) atomicAdd(overflows[i], 1u);
    return n;
}
#else
#define EDGE(e) 0.0
#ifdef SCAN_STATS
vec4 scan_stats = vec4(0.0);
#endif
#endif
