// The ray caster's two queries on a GPU: the closest hit (K = 1) and the first K distinct hits
// of each ray, over the 8-wide BVH that the CPU builds (src/raycast/wide.rs), uploaded as it is.
//
// CPU twin: `RayCaster::closest` and `RayCaster::hits` (src/raycast/mod.rs). The same traversal
// order, the same watertight test (Woop, Benthin, Wald, JCGT 2013) lane by lane on a pack of four
// triangles, the same lead behind the origin, the same rules for distinct hits and for ties. Two
// differences, both within the agreement the tests ask for (tests/stage_one/gpu.rs):
// - WGSL has no f64, so an edge function that comes out exactly 0 in f32 is not refined in f64
//   as the CPU does: such a ray counts as inside that edge (a hit the CPU may not report);
// - WGSL lets a driver fuse a multiply and an add and round a division to 2.5 ulp, so distances
//   may differ from the CPU's in their last bits (the edge functions are written so that fusing
//   cannot open a gap between two triangles: see `edge`).
// The host hands over finite, non-zero directions only (a ray without one is a miss).
// WGSL also lets a driver assume that no value is infinite or NaN, so nothing here relies on
// them: unused lanes are recognised by their `child` or `prim` of EMPTY (the host writes zeros
// into their boxes and corners), and "no bound yet" is the finite BIG.

const WIDTH: u32 = 8u;
const K_MAX: u32 = 16u;
const STACK: u32 = 128u;
const EMPTY: u32 = 0xffffffffu;
const LEAF: u32 = 0x80000000u;
const PACKS_SHIFT: u32 = 28u;
const INDEX_MASK: u32 = 0x0fffffffu;
const EPS: f32 = 1.1920929e-7;
// Rays start LEAD behind their origin (units of t); hits come back with it subtracted.
const LEAD: f32 = 1e-3;
// The far side of each box is stretched by this factor (Ize, JCGT 2013).
const ROBUST: f32 = 1.0000004768371582;
const BIG: f32 = 3.0e38;

// Eight child boxes plane by plane (rows lo x, lo y, lo z, hi x, hi y, hi z; one column per
// child), and each child's node index, leaf code (LEAF | (packs - 1) << PACKS_SHIFT | first
// pack) or EMPTY. 56 words, as `Wide::gpu_words` writes them.
struct Node {
    b: array<array<f32, 8>, 6>,
    child: array<u32, 8>,
}

// Four triangles corner by corner and axis by axis, v[corner][axis] holding the four lanes,
// and each lane's triangle id (EMPTY for an unused lane). 40 words.
struct Pack {
    v: array<array<vec4<f32>, 3>, 3>,
    prim: vec4<u32>,
}

struct Params {
    // Rays in this dispatch.
    n_rays: u32,
    // Hits wanted per ray (1 to K_MAX); 1 runs the closest-hit query.
    k: u32,
    // Invocations per row of the dispatch grid (workgroups in x times 64).
    row: u32,
    n_nodes: u32,
}

@group(0) @binding(0) var<storage, read> nodes: array<Node>;
@group(0) @binding(1) var<storage, read> packs: array<Pack>;
// Per ray: origin (xyz, w unused), then direction (xyz, w unused).
@group(0) @binding(2) var<storage, read> rays: array<vec4<f32>>;
// Per ray k slots: (t bits, triangle id, u bits, v bits); a slot past the last hit has id EMPTY.
@group(0) @binding(3) var<storage, read_write> hits: array<vec4<u32>>;
@group(0) @binding(4) var<uniform> params: Params;

// The watertight test's per-ray constants: the dominant axis kz, the other two (swapped for a
// negative dominant component, to keep the winding) and the shear mapping the ray onto +z.
struct Shear {
    o: vec3<f32>,
    kx: u32,
    ky: u32,
    kz: u32,
    s: vec3<f32>,
}

fn make_shear(o: vec3<f32>, d: vec3<f32>) -> Shear {
    let a = abs(d);
    var kz = 0u;
    if a.x < a.y || a.x < a.z {
        kz = select(1u, 2u, a.y < a.z);
    }
    var kx = (kz + 1u) % 3u;
    var ky = (kz + 2u) % 3u;
    if d[kz] < 0.0 {
        let t = kx;
        kx = ky;
        ky = t;
    }
    let s = vec3<f32>(d[kx], d[ky], 1.0) / vec3<f32>(d[kz]);
    return Shear(o, kx, ky, kz, s);
}

struct PackHits {
    mask: vec4<bool>,
    t: vec4<f32>,
    u: vec4<f32>,
    v: vec4<f32>,
}

// The edge function px·qy − py·qx of corners p and q, lane by lane. Two triangles that share an
// edge see it with its corners swapped, and watertightness needs the two values to be exact
// negatives. Without fused multiply-adds they are; but a driver may fuse px·qy − py·qx into
// fma(px, qy, −py·qx), which rounds differently once the corners are swapped, and a ray along the
// edge could then miss both triangles. So both compute it from the same corner first (the one with
// the smaller x, then y) and negate: the same bits whatever the driver fuses, and without fusing
// exactly the CPU's value.
fn edge(px: vec4<f32>, py: vec4<f32>, qx: vec4<f32>, qy: vec4<f32>) -> vec4<f32> {
    let swap = (px > qx) | ((px == qx) & (py > qy));
    let ux = select(px, qx, swap);
    let uy = select(py, qy, swap);
    let wx = select(qx, px, swap);
    let wy = select(qy, py, swap);
    let e = ux * wy - uy * wx;
    // 0 − e rather than −e: an e of +0 stays +0, as the CPU's a − b of equal products is.
    return select(e, vec4<f32>(0.0) - e, swap);
}

// The watertight test on the four lanes of a pack at once, t in (t_min, t_max).
fn intersect_pack(sh: Shear, p: Pack, t_min: f32, t_max: f32) -> PackHits {
    let ox = vec4<f32>(sh.o[sh.kx]);
    let oy = vec4<f32>(sh.o[sh.ky]);
    let oz = vec4<f32>(sh.o[sh.kz]);
    let sx = vec4<f32>(sh.s.x);
    let sy = vec4<f32>(sh.s.y);
    let sz = vec4<f32>(sh.s.z);
    let za = p.v[0][sh.kz] - oz;
    let zb = p.v[1][sh.kz] - oz;
    let zc = p.v[2][sh.kz] - oz;
    let ax = (p.v[0][sh.kx] - ox) - sx * za;
    let ay = (p.v[0][sh.ky] - oy) - sy * za;
    let bx = (p.v[1][sh.kx] - ox) - sx * zb;
    let by = (p.v[1][sh.ky] - oy) - sy * zb;
    let cx = (p.v[2][sh.kx] - ox) - sx * zc;
    let cy = (p.v[2][sh.ky] - oy) - sy * zc;
    // The CPU's edge functions, eu = cx·by − cy·bx, ev = ax·cy − ay·cx, ew = bx·ay − by·ax,
    // each taken with its two corners in a canonical order (see `edge`).
    let eu = edge(cx, cy, bx, by);
    let ev = edge(ax, ay, cx, cy);
    let ew = edge(bx, by, ax, ay);
    let zero = vec4<f32>(0.0);
    let negative = (eu < zero) | (ev < zero) | (ew < zero);
    let positive = (eu > zero) | (ev > zero) | (ew > zero);
    let det = eu + ev + ew;
    let t_scaled = eu * (sz * za) + ev * (sz * zb) + ew * (sz * zc);
    let used = p.prim != vec4<u32>(EMPTY);
    let ok = used & !(negative & positive) & (det != zero);
    // A division by a zero det is masked out below; keep it away from the divider anyway.
    let inv = vec4<f32>(1.0) / select(vec4<f32>(1.0), det, ok);
    let t = t_scaled * inv;
    let mask = ok & (abs(t) <= vec4<f32>(BIG)) & (t > vec4<f32>(t_min)) & (t < vec4<f32>(t_max));
    return PackHits(mask, t, ev * inv, ew * inv);
}

// The closest hit so far (best_tri EMPTY: none), or the k-hit list, per invocation.
var<private> best_t: f32;
var<private> best_tri: u32;
var<private> best_u: f32;
var<private> best_v: f32;
var<private> list_t: array<f32, K_MAX>;
var<private> list_tri: array<u32, K_MAX>;
var<private> list_u: array<f32, K_MAX>;
var<private> list_v: array<f32, K_MAX>;
var<private> list_len: u32;

// The smallest float above a positive finite x.
fn next_up(x: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(x) + 1u);
}

// The closest-hit leaf handler (`ClosestHit::visit`): of hits at one distance, the smallest
// triangle id wins, so the answer does not depend on the tree.
fn visit_closest(p: Pack, t_max_in: f32) -> f32 {
    var t_max = t_max_in;
    var limit = t_max;
    if best_tri != EMPTY {
        limit = next_up(t_max);
    }
    let sh = current_shear;
    let h = intersect_pack(sh, p, LEAD, limit);
    for (var l = 0u; l < 4u; l++) {
        if h.mask[l] {
            let prim = p.prim[l];
            let t = h.t[l];
            if best_tri == EMPTY || t < best_t || (t == best_t && prim < best_tri) {
                t_max = t;
                best_t = t;
                best_tri = prim;
                best_u = h.u[l];
                best_v = h.v[l];
            }
        }
    }
    return t_max;
}

// Two hits closer than this are one surface seen twice (a shared edge, a split primitive).
fn same_surface(ta: f32, tria: u32, tb: f32, trib: u32) -> bool {
    return tria == trib || abs(ta - tb) <= 4.0 * EPS * max(ta, tb);
}

// Where a hit (t, tri) goes in the ascending list's first n entries, ordered by (t, id).
fn partition_point(n: u32, t: f32, tri: u32) -> u32 {
    var pos = 0u;
    while pos < n && (list_t[pos] < t || (list_t[pos] == t && list_tri[pos] < tri)) {
        pos++;
    }
    return pos;
}

fn put(i: u32, t: f32, tri: u32, u: f32, v: f32) {
    list_t[i] = t;
    list_tri[i] = tri;
    list_u[i] = u;
    list_v[i] = v;
}

fn copy_slot(dst: u32, src: u32) {
    put(dst, list_t[src], list_tri[src], list_u[src], list_v[src]);
}

// `insert_distinct`: a duplicate of an earlier entry is dropped; otherwise an earlier copy of
// the same triangle further along (a split primitive) goes, then `insert_distinct_fixed`.
fn insert_distinct(t: f32, tri: u32, u: f32, v: f32, k: u32) {
    let pos0 = partition_point(list_len, t, tri);
    let duplicate = pos0 > 0u && same_surface(list_t[pos0 - 1u], list_tri[pos0 - 1u], t, tri);
    if !duplicate {
        var w = 0u;
        for (var r = 0u; r < list_len; r++) {
            if list_tri[r] != tri {
                copy_slot(w, r);
                w++;
            }
        }
        list_len = w;
    }
    // `insert_distinct_fixed`.
    let n = list_len;
    let pos = partition_point(n, t, tri);
    if pos == k || (pos > 0u && same_surface(list_t[pos - 1u], list_tri[pos - 1u], t, tri)) {
        return;
    }
    var end = pos;
    while end < n && same_surface(t, tri, list_t[end], list_tri[end]) {
        end++;
    }
    if end == pos {
        // Shift the tail right by one, the k-th falling off a full list.
        let new_n = min(n + 1u, k);
        var i = new_n - 1u;
        while i > pos {
            copy_slot(i, i - 1u);
            i--;
        }
        put(pos, t, tri, u, v);
        list_len = new_n;
    } else {
        // The hit stands for the entries [pos, end) it merges with.
        put(pos, t, tri, u, v);
        var j = 0u;
        while end + j < n {
            copy_slot(pos + 1u + j, end + j);
            j++;
        }
        list_len = n - (end - pos) + 1u;
    }
}

// The k-hit leaf handler (`KHits::visit`): once k hits are held, the far bound is slightly
// beyond the k-th, so exact ties still reach the test.
fn visit_k(p: Pack, t_max: f32, k: u32) -> f32 {
    let h = intersect_pack(current_shear, p, LEAD, t_max);
    for (var l = 0u; l < 4u; l++) {
        if h.mask[l] {
            insert_distinct(h.t[l] - LEAD, p.prim[l], h.u[l], h.v[l], k);
        }
    }
    if list_len == k {
        return (list_t[k - 1u] + LEAD) * (1.0 + 8.0 * EPS);
    }
    return t_max;
}

var<private> current_shear: Shear;

fn visit_leaf(code: u32, t_max: f32, k: u32) -> f32 {
    let first = code & INDEX_MASK;
    let n = ((code & ~LEAF) >> PACKS_SHIFT) + 1u;
    var t = t_max;
    for (var i = 0u; i < n; i++) {
        if k == 1u {
            t = visit_closest(packs[first + i], t);
        } else {
            t = visit_k(packs[first + i], t, k);
        }
    }
    return t;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ray = gid.y * params.row + gid.x;
    if ray >= params.n_rays {
        return;
    }
    let k = params.k;
    best_tri = EMPTY;
    best_t = BIG;
    list_len = 0u;
    if params.n_nodes > 0u {
        // The ray the CPU traces: -0.0 made +0.0, the origin moved LEAD behind.
        let d = rays[2u * ray + 1u].xyz + vec3<f32>(0.0);
        let o = rays[2u * ray].xyz - d * LEAD;
        current_shear = make_shear(o, d);
        // The slab test's constants: a tiny component gets a finite huge inverse.
        let tiny = abs(d) < vec3<f32>(1e-30);
        let inv = select(vec3<f32>(1.0) / select(d, vec3<f32>(1.0), tiny), select(vec3<f32>(1e30), vec3<f32>(-1e30), d < vec3<f32>(0.0)), tiny);
        let neg = inv < vec3<f32>(0.0);
        let near = vec3<u32>(0u, 1u, 2u) + select(vec3<u32>(0u), vec3<u32>(3u), neg);
        let far = vec3<u32>(3u, 4u, 5u) - select(vec3<u32>(0u), vec3<u32>(3u), neg);

        var stack_code: array<u32, STACK>;
        var stack_dist: array<f32, STACK>;
        var sp = 1u;
        stack_code[0] = 0u;
        stack_dist[0] = LEAD;
        var t_max = BIG;
        loop {
            if sp == 0u {
                break;
            }
            sp--;
            let c = stack_code[sp];
            if stack_dist[sp] > t_max * ROBUST {
                continue;
            }
            if (c & LEAF) != 0u {
                t_max = visit_leaf(c, t_max, k);
                continue;
            }
            // Push the entered children farthest first, so the nearest is popped next.
            let base = sp;
            for (var i = 0u; i < WIDTH; i++) {
                let child = nodes[c].child[i];
                if child == EMPTY {
                    continue;
                }
                let t0 = max(
                    max((nodes[c].b[near.x][i] - o.x) * inv.x, (nodes[c].b[near.y][i] - o.y) * inv.y),
                    max((nodes[c].b[near.z][i] - o.z) * inv.z, LEAD),
                );
                let t1 = min(
                    min((nodes[c].b[far.x][i] - o.x) * inv.x, (nodes[c].b[far.y][i] - o.y) * inv.y),
                    min((nodes[c].b[far.z][i] - o.z) * inv.z, t_max),
                ) * ROBUST;
                if !(t0 <= t1) || sp >= STACK {
                    continue;
                }
                var j = sp;
                while j > base && stack_dist[j - 1u] < t0 {
                    stack_code[j] = stack_code[j - 1u];
                    stack_dist[j] = stack_dist[j - 1u];
                    j--;
                }
                stack_code[j] = child;
                stack_dist[j] = t0;
                sp++;
            }
        }
    }
    let out = ray * k;
    if k == 1u {
        hits[out] = vec4<u32>(bitcast<u32>(best_t - LEAD), best_tri, bitcast<u32>(best_u), bitcast<u32>(best_v));
        return;
    }
    for (var i = 0u; i < k; i++) {
        if i < list_len {
            hits[out + i] = vec4<u32>(bitcast<u32>(list_t[i]), list_tri[i], bitcast<u32>(list_u[i]), bitcast<u32>(list_v[i]));
        } else {
            hits[out + i] = vec4<u32>(0u, EMPTY, 0u, 0u);
        }
    }
}
