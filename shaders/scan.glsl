// Where a light's visibility changes along a camera ray, for frame.glsl's lit intervals (built
// with SCAN 1, for lights with something in their shadow maps in front of the fog, render.py).
// Needs common.glsl, medium.glsl and raycast.glsl.
//
// llvmpipe runs every instruction of a loop body for all its SIMD lanes, whatever the branches
// say, and stops a loop only when no lane wants another iteration. So the walk is one loop whose
// every iteration does the same work, one step, and lanes that are done sooner only wait.

// render.py defines MAX_EDGES, and BLOCK_SHIFT and BLOCK2_SHIFT: log2 of the texels per block
// side (and cells per group), and of the blocks per coarse block side (and groups per coarse group).
const int BLOCK = 1 << BLOCK_SHIFT;
const int BLOCK2 = 1 << BLOCK2_SHIFT;

uniform int scan;                  // equal cells across the ray's span in the fog
uniform int halvings;              // bisection steps per shadow edge
uniform sampler2D shadow_blocks;   // render.py: per BLOCK^2 texels of a sphere light's cube face the
                                   // nearest and farthest occluder distance over the block and its 8
                                   // neighbours; from row blocks2_row on, the same per BLOCK2^2 blocks
uniform int blocks2_row;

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

// The visibility shared by every point of a stretch of ray in one cube face from texel ta to tb
// (distances from the light no more than `far`, no less than `near`), by the bounds of the
// blocks of 2^shift texels (per_side per face side, from atlas row `row` of shadow_blocks) around
// the block of its texel midpoint; -1 where they cannot tell. In one face the stretch projects to
// a straight line, inside the box of its end texels, and the 3 x 3 blocks hold any box no more
// than two blocks wide.
float stretch_visibility(int face_a, ivec2 ta, int face_b, ivec2 tb, float far, float near, int slot,
                         int shift, int per_side, int row) {
    ivec2 c = ((ta + tb) >> 1) >> shift;
    bool within = face_a == face_b && all(greaterThanEqual(min(ta, tb) >> shift, c - 1))
                  && all(lessThanEqual(max(ta, tb) >> shift, c + 1));
    vec2 occluders = texelFetch(shadow_blocks, c + ivec2(face_a, slot) * per_side + ivec2(0, row), 0).rg;
    float keep = keep_bias();
    return !within ? -1.0 : occluders.x >= far * keep ? 1.0 : occluders.y < near * keep ? 0.0 : -1.0;
}

vec2 turn_by(vec2 cs, vec2 turn) {   // (cos, sin) of u + du from those of u and du
    return vec2(cs.x * turn.x - cs.y * turn.y, cs.y * turn.x + cs.x * turn.y);
}

// The shadow edges of light i along o + t d over [ua, ub] (raycast.glsl's u), at most MAX_EDGES:
// their u in `edge`, their count returned, and the visibility at ua in v0 (edges alternate from it).
//   1. scan: `scan` equal cells; a cell whose two ends differ holds an edge (an even number of
//      changes inside one cell is not seen, as the fixed-step march does not see a shadow thinner
//      than its cell). A sphere light's scan looks at coarse groups of BLOCK * BLOCK2 cells, the
//      groups of BLOCK cells of a coarse group it cannot decide, and the cells of a group it cannot
//      decide (stretch_visibility); a lookup per cell would say the same.
//      Every position follows from the loop counters alone, not from what a lookup said: the
//      lookups of a loop do not wait for one another (llvmpipe runs each loop for its slowest SIMD
//      lane, with masks, so a walk whose next step depends on the last lookup waits on memory).
//   2. edges: each such cell halved `halvings` times, to where visibility changes.
// A point of the ray at equiangular (cos, sin) of u: t = b + h tan(u), its offset from the light's
// distance, and the shadow-map face and texel it falls in.
struct RayPoint { vec2 cs; float t; float dist; int face; ivec2 texel; };

RayPoint ray_point(vec2 cs, Nodes q, vec3 from_light, vec3 d) {
    RayPoint p;
    p.cs = cs;
    p.t = q.b + q.h * cs.y / max(cs.x, 1e-7);
    vec3 b = from_light + p.t * d;
    p.dist = length(b);
    p.texel = face_texel(b, p.face);
    return p;
}

// stretch_visibility between two points, nearest the light where the stretch passes its closest point.
float stretch_between(RayPoint a, RayPoint b, Nodes q, int slot, int shift, int per_side, int row) {
    float near = q.b > a.t && q.b < b.t ? q.h : min(a.dist, b.dist);
    return stretch_visibility(a.face, a.texel, b.face, b.texel, max(a.dist, b.dist), near, slot, shift, per_side, row);
}

int scan_edges(int i, vec3 o, vec3 d, Nodes q, float ua, float ub, out float v0, out float edge[MAX_EDGES]) {
    float cell = (ub - ua) / float(scan);
    int cells[MAX_EDGES];
    int n = 0;
    v0 = visibility(i, o + node_t(i, q, ua) * d);
    float v_prev = v0;
#if LIGHT_KIND == 0   // LIGHT_SPHERE
    // t = b + h tan(u) as b + h sin/cos, with (cos, sin) of u turned on by the cells' angle: no tan per cell.
    int slot = int(lights[i].intensity_slot.w);
    float keep = keep_bias();
    int blocks = (shadow_size + BLOCK - 1) / BLOCK;
    int blocks2 = (blocks + BLOCK2 - 1) / BLOCK2;
    vec3 from_light = o - lights[i].position_kind.xyz;
    vec2 turn1 = vec2(cos(cell), sin(cell));
    vec2 turn_group = vec2(cos(float(BLOCK) * cell), sin(float(BLOCK) * cell));
    vec2 turn_coarse = vec2(cos(float(BLOCK * BLOCK2) * cell), sin(float(BLOCK * BLOCK2) * cell));
    // a stretch's start, then each stretch's end from the one before it, by the loop's own turn
    RayPoint p0 = ray_point(vec2(cos(ua), sin(ua)), q, from_light, d);
    for (int G = 0; G < scan / (BLOCK * BLOCK2); ++G) {
        RayPoint p1 = ray_point(turn_by(p0.cs, turn_coarse), q, from_light, d);
        float v_coarse = stretch_between(p0, p1, q, slot, BLOCK_SHIFT + BLOCK2_SHIFT, blocks2, blocks2_row);
        if (v_coarse >= 0.0) {
            if (v_coarse != v_prev && n < MAX_EDGES) { cells[n] = G * BLOCK * BLOCK2; ++n; }
            v_prev = v_coarse;
        }
        RayPoint pg = p0;
        for (int g = 0; g < (v_coarse >= 0.0 ? 0 : BLOCK2); ++g) {
            RayPoint ph = ray_point(turn_by(pg.cs, turn_group), q, from_light, d);
            float v_group = stretch_between(pg, ph, q, slot, BLOCK_SHIFT, blocks, 0);
            if (v_group >= 0.0) {
                if (v_group != v_prev && n < MAX_EDGES) { cells[n] = (G * BLOCK2 + g) * BLOCK; ++n; }
                v_prev = v_group;
            }
            vec2 cs_k = pg.cs;
            for (int k = 0; k < (v_group >= 0.0 ? 0 : BLOCK); ++k) {
                cs_k = turn_by(cs_k, turn1);
                vec3 b_k = from_light + (q.b + q.h * cs_k.y / max(cs_k.x, 1e-7)) * d;
                int face_k;
                ivec2 texel_k = face_texel(b_k, face_k) + ivec2(face_k, slot) * shadow_size;
                float v = texelFetch(shadow_atlas, texel_k, 0).r >= length(b_k) * keep ? 1.0 : 0.0;
                if (v != v_prev && n < MAX_EDGES) { cells[n] = (G * BLOCK2 + g) * BLOCK + k; ++n; }
                v_prev = v;
            }
            pg = ph;
        }
        p0 = p1;
    }
#else
    for (int k = 0; k < scan; ++k) {
        float v = visibility(i, o + (ua + float(k + 1) * cell) * d);
        if (v != v_prev && n < MAX_EDGES) { cells[n] = k; ++n; }
        v_prev = v;
    }
#endif
    for (int e = 0; e < n; ++e) {
        float lo = ua + float(cells[e]) * cell, hi = lo + cell;
        float v_a = (e & 1) == 0 ? v0 : 1.0 - v0;
        for (int j = 0; j < halvings; ++j) {
            float um = 0.5 * (lo + hi);
            if (visibility(i, o + node_t(i, q, um) * d) == v_a) lo = um; else hi = um;
        }
        edge[e] = 0.5 * (lo + hi);
    }
    return n;
}
