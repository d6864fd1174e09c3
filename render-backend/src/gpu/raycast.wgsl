// The `gpu` backend's ray caster: one invocation per pixel. It mirrors the reference ray caster
// step by step (sample grid, LUT indexing, compositing, the depth-heuristic state machine,
// empty-space skipping), with the volume read through the texture unit: hardware trilinear
// filtering, or texel loads for nearest.

// The camera's constants, which change every frame. Keep in sync with `View` in mod.rs.
struct View {
    inv: array<vec4f, 4>,   // columns of (P·MV)^-1, f32
    clip_z: vec4f,          // rows 2 and 3 of P·MV
    clip_w: vec4f,
    viewport: vec4f,        // l, b, w, h
    depth: vec4f,           // a_near, a_far, quantization steps, Δs
    cut: vec4u,             // cut mode, bounds, probe bins, layers
    axis: vec4f,            // eye depth of an object-space point (a model-view row)
    bounds: array<vec4f, 2>,// the slabs' bounds, ascending
    hist: vec4f,            // the probe's eye-depth range: lo, hi
};

// The volume's and the settings' constants. Keep in sync with `Params` in mod.rs.
struct Params {
    lo: vec4f,              // volume box
    hi: vec4f,
    vscale: vec4f,          // object -> continuous voxel coordinates
    voff: vec4f,
    dims: vec4f,            // voxel counts; w: LUT entries
    voxel: vec4f,           // one voxel per axis, object units
    shading: vec4f,         // ambient, diffuse, specular
    thr: vec4f,             // threshold, relative threshold, early termination, hole alpha
    cfg: vec4u,             // width, height, heuristic, flags
    grid: vec4u,            // macro cells per axis, cell edge in voxels
    extra: vec4u,           // shininess, pair-table entries per side, macro cells per coarse cell
};

const TRILINEAR: u32 = 1u;
const MIP: u32 = 2u;
const SHADED: u32 = 4u;
const SKIP: u32 = 8u;
// Deferred shading: composite unlit color and the mean normal (`reprojection::shading`).
const DEFERRED: u32 = 16u;
// Pre-integrated pieces between samples (`crate::raycast` module notes).
const PREINT: u32 = 32u;
// `Gradient::Smooth`: the normal from the 8 corners of the cube ±1 voxel.
const SMOOTH_GRADIENT: u32 = 64u;

// DepthHeuristic::ALL order.
const H_ENTRY: u32 = 0u;
const H_EXIT: u32 = 1u;
const H_MIDPOINT: u32 = 2u;
const H_PEAK: u32 = 3u;
const H_THRESHOLD: u32 = 4u;
const H_GRADIENT: u32 = 5u;
const H_RELATIVE: u32 = 6u;
const H_ENTRY_EXIT_MEAN: u32 = 7u;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var volume: texture_3d<f32>;
@group(0) @binding(2) var trilinear: sampler;
// Row 0: straight RGB and step-corrected alpha; row 1: uncorrected alpha (for MIP) in r.
@group(0) @binding(3) var lut: texture_2d<f32>;
// 1 where a macro cell is invisible under the transfer function, 2 where its coarse cell is too.
@group(0) @binding(4) var<storage, read> empty_cells: array<u32>;
@group(0) @binding(5) var<storage, read_write> out_color: array<u32>;
@group(0) @binding(6) var<storage, read_write> out_depth: array<u32>;
// covered, holes, samples (low, high), then the probe's bins (low, high each).
@group(0) @binding(7) var<storage, read_write> stats: array<atomic<u32>>;
// Octahedral mean normals (deferred shading only; one u32 per pixel).
@group(0) @binding(8) var<storage, read_write> out_normal: array<u32>;
// The pre-integrated table, premultiplied: texel (back, front). 1×1 when unused.
@group(0) @binding(9) var pairs: texture_2d<f32>;
// Read-only storage, not uniform: lavapipe compiles a shader variant for every new set of
// uniform values that steer branches, and the camera's change every frame.
@group(0) @binding(10) var<storage, read> V: View;
// Multi-layer frames, per layer a plane: colors, and front | back << 16 depth codes.
@group(0) @binding(11) var<storage, read_write> layer_color: array<u32>;
@group(0) @binding(12) var<storage, read_write> layer_depth: array<u32>;

var<workgroup> wg_covered: atomic<u32>;
var<workgroup> wg_holes: atomic<u32>;
var<workgroup> wg_samples: atomic<u32>;

fn flag(f: u32) -> bool {
    return (P.cfg.w & f) != 0u;
}

fn voxel_coord(p: vec3f) -> vec3f {
    return p * P.vscale.xyz + P.voff.xyz;
}

fn sample(p: vec3f) -> f32 {
    let v = voxel_coord(p);
    if flag(TRILINEAR) {
        // Voxel centres sit at texel centres; clamp-to-edge matches the CPU's clamp.
        return textureSampleLevel(volume, trilinear, (v + 0.5) / P.dims.xyz, 0.0).r;
    }
    let i = min(vec3i(max(floor(v + 0.5), vec3f(0.0))), vec3i(P.dims.xyz) - 1);
    return textureLoad(volume, i, 0).r;
}

fn lut_index(s: f32) -> i32 {
    let n = i32(P.dims.w);
    return clamp(i32(s * f32(n - 1) + 0.5), 0, n - 1);
}

fn pow_int(x: f32, n0: u32) -> f32 {
    var r = 1.0;
    var b = x;
    var n = n0;
    while n > 0u {
        if (n & 1u) == 1u { r *= b; }
        b *= b;
        n >>= 1u;
    }
    return r;
}

// The unit normal from the settings' gradient (central differences, or the cube's corners)
// turned toward the eye (zero where the gradient is undefined), as the reference computes it.
fn normal_at(p: vec3f, d: vec3f) -> vec3f {
    let e = P.voxel.xyz;
    var g: vec3f;
    if (P.cfg.w & SMOOTH_GRADIENT) != 0u {
        g = vec3f(0.0);
        for (var c = 0u; c < 8u; c++) {
            let sg = select(vec3f(-1.0), vec3f(1.0), vec3<bool>((c & 1u) != 0u, (c & 2u) != 0u, (c & 4u) != 0u));
            g += sg * sample(p + sg * e);
        }
        g *= 0.125;
    } else {
        g = vec3f(
            sample(p + vec3f(e.x, 0.0, 0.0)) - sample(p - vec3f(e.x, 0.0, 0.0)),
            sample(p + vec3f(0.0, e.y, 0.0)) - sample(p - vec3f(0.0, e.y, 0.0)),
            sample(p + vec3f(0.0, 0.0, e.z)) - sample(p - vec3f(0.0, 0.0, e.z)),
        ) * 0.5;
    }
    if length(g) < 2e-3 { return vec3f(0.0); }
    let n = -normalize(g / e);
    return select(n, -n, dot(n, d) > 0.0);
}

// Blinn-Phong with a headlight, as the reference shades.
fn shade(n: vec3f, d: vec3f, rgb: vec3f) -> vec3f {
    if all(n == vec3f(0.0)) { return rgb; }
    let ndl = abs(dot(n, -d));
    let spec = P.shading.z * pow_int(ndl, P.extra.x);
    return min(rgb * (P.shading.x + P.shading.y * ndl) + spec, vec3f(1.0));
}

fn sign_not_zero(v: f32) -> f32 {
    return select(-1.0, 1.0, v >= 0.0);
}

// `reprojection::shading::encode_normal`: direction octahedral in 12 + 12 bits, length (≤ 1)
// in the top 8; 0 for none. Keep in sync.
fn encode_normal(m: vec3f) -> u32 {
    let l1 = abs(m.x) + abs(m.y) + abs(m.z);
    if !(l1 > 1e-20) { return 0u; }
    let p = m / l1;
    var e = p.xy;
    if p.z < 0.0 {
        e = vec2f((1.0 - abs(p.y)) * sign_not_zero(p.x), (1.0 - abs(p.x)) * sign_not_zero(p.y));
    }
    let q = vec2u(1u) + vec2u(round((clamp(e, vec2f(-1.0), vec2f(1.0)) * 0.5 + 0.5) * 4094.0));
    let len = max(u32(round(min(length(m), 1.0) * 255.0)), 1u);
    return q.x | (q.y << 12u) | (len << 24u);
}

struct Ray {
    o: vec3f,
    d: vec3f,
    t0: f32,
    t1: f32,
};

fn t_of(r: Ray, k: f32) -> f32 {
    return r.t0 + (k + 0.5) * V.depth.w;
}

// For a sample in a transparent macro cell: the next sample index past the cell; else -1.
fn skip_to(r: Ray, p: vec3f, t: f32, k: f32) -> f32 {
    if !flag(SKIP) { return -1.0; }
    var cell = f32(P.grid.w);
    let v = voxel_coord(p);
    var cf = floor(clamp(v, vec3f(0.0), P.dims.xyz - 1.0) * (1.0 / cell));
    let c = vec3u(cf);
    let ci = c.x + c.y * P.grid.x + c.z * P.grid.x * P.grid.y;
    let e = empty_cells[ci];
    if e == 0u { return -1.0; }
    if e == 2u {
        // The min/max tree's coarse level (`grid::COARSE`): jump past the whole coarse cell.
        cell *= f32(P.extra.z);
        cf = floor(cf / f32(P.extra.z));
    }
    var t_exit = 3.4e38;
    for (var a = 0; a < 3; a++) {
        let dv = r.d[a] * P.vscale[a];
        let bound = (cf[a] + select(0.0, 1.0, dv > 0.0)) * cell;
        if abs(dv) > 1e-12 {
            t_exit = min(t_exit, t + (bound - v[a]) / dv);
        }
    }
    let kk = (t_exit - r.t0) / V.depth.w - 0.5;
    return max(ceil(kk), k + 1.0);
}

// Multi-layer frames: each contribution cut at the frame's slabs of eye depth, as
// `cpu::cut::Layering` cuts a SIMD lane and `raycast::layers::Segmenter::finish_slabs` a
// reference ray. Keep the rules in sync. Eye depth grows along a ray, so the open segment's slab
// only grows: one compare with its end per contribution.
const CUT_SLABS: u32 = 1u;
// The probe: every contribution's opacity into bins of eye depth.
const CUT_HISTOGRAM: u32 = 2u;
// Fixed point of the probe's sums. Keep in sync with `HIST_SCALE` in mod.rs.
const HIST_SCALE: f32 = 16777216.0;

struct CutState {
    open: bool,
    slab: u32,
    // Where the open slab ends (eye depth).
    next: f32,
    // The open segment's sums of w·rgb and w, and its first and last t.
    sum: vec4f,
    front: f32,
    back: f32,
    // The ray's opacity in front of the open segment, and so far.
    before: f32,
    acc: f32,
    // The probe: the bin being summed on this ray, and its sum.
    bin: i32,
    bin_w: f32,
};

var<private> cut: CutState;
var<private> cut_ray: Ray;
var<private> cut_pixel: u32;

fn cut_begin(r: Ray, pixel: u32) {
    cut = CutState(false, 0u, 0.0, vec4f(0.0), 0.0, 0.0, 0.0, 0.0, -1, 0.0);
    cut_ray = r;
    cut_pixel = pixel;
}

fn eye_depth(t: f32) -> f32 {
    return dot(V.axis.xyz, cut_ray.o + cut_ray.d * t) + V.axis.w;
}

// A contribution at `t` of weight `w` (transmittance × opacity) and color `wc` (= w · rgb).
fn cut_add(t: f32, wc: vec3f, w: f32) {
    if V.cut.x == 0u || !(w > 0.0) { return; }
    let e = eye_depth(t);
    if V.cut.x == CUT_HISTOGRAM {
        let n = f32(V.cut.z);
        let b = i32(clamp(floor((e - V.hist.x) / (V.hist.y - V.hist.x) * n), 0.0, n - 1.0));
        if b != cut.bin {
            hist_flush();
            cut.bin = b;
        }
        cut.bin_w += w;
        return;
    }
    if cut.open && e >= cut.next { cut_flush(); }
    if !cut.open {
        // Bounds ascend: the slab is the count of bounds at or before e, its end the first past.
        var slab = 0u;
        var next = 3.4e38;
        for (var i = 0u; i < V.cut.y; i++) {
            let b = V.bounds[i / 4u][i % 4u];
            if e >= b { slab++; } else { next = min(next, b); }
        }
        cut.open = true;
        cut.slab = slab;
        cut.next = next;
        cut.sum = vec4f(0.0);
        cut.front = t;
        cut.before = cut.acc;
    }
    cut.sum += vec4f(wc, w);
    cut.back = t;
    cut.acc += w;
}

// The open segment into its layer, over the transmittance in front of it (`layers::local`),
// unless too faint for 8 bits, as the reference writes layers.
fn cut_flush() {
    cut.open = false;
    let c = min(cut.sum / max(1.0 - cut.before, 1e-6), vec4f(1.0));
    let a = to_u8(c.a);
    if a == 0u { return; }
    let i = cut.slab * P.cfg.x * P.cfg.y + cut_pixel;
    layer_color[i] = to_u8(c.r) | (to_u8(c.g) << 8u) | (to_u8(c.b) << 16u) | (a << 24u);
    layer_depth[i] = depth_code(cut_ray, cut.front) | (depth_code(cut_ray, cut.back) << 16u);
}

fn hist_flush() {
    if cut.bin >= 0 && cut.bin_w > 0.0 {
        let q = u32(round(cut.bin_w * HIST_SCALE));
        let b = 4u + 2u * u32(cut.bin);
        let old = atomicAdd(&stats[b], q);
        if old > 0xffffffffu - q { atomicAdd(&stats[b + 1u], 1u); }
    }
    cut.bin_w = 0.0;
}

// The ray has ended: its open segment, or its probe sum, is handed on.
fn cut_end() {
    if V.cut.x == CUT_HISTOGRAM { hist_flush(); }
    if cut.open { cut_flush(); }
}

struct Tracker {
    has_entry: bool,
    entry_t: f32,
    entry_acc: f32,
    exit_t: f32,
    peak_a: f32,
    peak_t: f32,
    grad_v: f32,
    grad_t: f32,
    has_grad: bool,
    prev_a: f32,
    crossed: bool,
    crossed_t: f32,
};

fn push(tr: ptr<function, Tracker>, t: f32, alpha: f32, acc: f32) {
    if alpha > 0.0 {
        if !(*tr).has_entry {
            (*tr).has_entry = true;
            (*tr).entry_t = t;
            (*tr).entry_acc = acc;
        }
        (*tr).exit_t = t;
        if alpha > (*tr).peak_a {
            (*tr).peak_a = alpha;
            (*tr).peak_t = t;
        }
    }
    let g = abs(alpha - (*tr).prev_a);
    if g > (*tr).grad_v {
        (*tr).grad_v = g;
        (*tr).grad_t = t;
        (*tr).has_grad = true;
    }
    (*tr).prev_a = alpha;
    if !(*tr).crossed && acc >= P.thr.x {
        (*tr).crossed = true;
        (*tr).crossed_t = t;
    }
}

struct RayOut {
    rgba: vec4f,
    depth_t: f32,
    has_depth: bool,
    samples: u32,
    // Deferred: the opacity-weighted sum of normals.
    normal: vec3f,
};

// Second pass of the two-pass heuristics: the first sample where accumulated opacity reaches
// `goal`; x: its t, y: 1 if found, z: samples taken.
fn second_pass(r: Ray, goal: f32) -> vec3f {
    var a_acc = 0.0;
    var k = 0.0;
    var n = 0u;
    loop {
        let t = t_of(r, k);
        if t >= r.t1 { break; }
        let p = r.o + r.d * t;
        let next = skip_to(r, p, t, k);
        if next >= 0.0 { k = next; continue; }
        n++;
        let a = textureLoad(lut, vec2i(lut_index(sample(p)), 0), 0).a;
        a_acc += (1.0 - a_acc) * a;
        if a_acc >= goal { return vec3f(t, 1.0, f32(n)); }
        k += 1.0;
    }
    return vec3f(0.0, 0.0, f32(n));
}

// Where a pair-table lookup reads: lower bins and the upper ones' weights (`PairTable::bin`).
struct PairBins { i: i32, j: i32, fx: f32, fy: f32 };

fn pair_bins(front: f32, back: f32) -> PairBins {
    let n = i32(P.extra.y);
    let top = f32(n - 1);
    let x = clamp(front * top, 0.0, top);
    let i = min(i32(floor(x)), n - 2);
    let y = clamp(back * top, 0.0, top);
    let j = min(i32(floor(y)), n - 2);
    return PairBins(i, j, x - f32(i), y - f32(j));
}

// Bilinear along back then front, from table row `row0` on (0: RGBA; n: `at`).
fn pair_bilerp(b: PairBins, row0: i32) -> vec4f {
    let e00 = textureLoad(pairs, vec2i(b.j, row0 + b.i), 0);
    let e01 = textureLoad(pairs, vec2i(b.j + 1, row0 + b.i), 0);
    let e10 = textureLoad(pairs, vec2i(b.j, row0 + b.i + 1), 0);
    let e11 = textureLoad(pairs, vec2i(b.j + 1, row0 + b.i + 1), 0);
    let lo = e00 + (e01 - e00) * b.fy;
    let hi = e10 + (e11 - e10) * b.fy;
    return lo + (hi - lo) * b.fx;
}

// `tf::PairTable::lookup` before the division: premultiplied RGB and α. Keep in sync.
fn pair(front: f32, back: f32) -> vec4f {
    return pair_bilerp(pair_bins(front, back), 0);
}

// Where between `front_t` and `back_t` the piece of values `front`..`back` sits, with `a` its
// table opacity: `tf::PairTable::lookup_at` (rows n..2n hold `at`), as the SIMD `piece_at`.
// Keep in sync.
fn piece_at(front: f32, back: f32, a: f32, front_t: f32, back_t: f32) -> f32 {
    var w = 0.5;
    if a > 0.0 {
        w = clamp(pair_bilerp(pair_bins(front, back), i32(P.extra.y)).x / a, 0.0, 1.0);
    }
    return front_t + (back_t - front_t) * w;
}

// `tf::piece_alpha`. Keep in sync.
fn piece_alpha(a: f32, ratio: f32) -> f32 {
    if a <= 0.0 { return 0.0; }
    if a >= 1.0 { return 1.0; }
    if ratio == 1.0 { return a; }
    if ratio == 0.5 { return 1.0 - sqrt(1.0 - a); }
    return 1.0 - pow(1.0 - a, ratio);
}

struct Pieces {
    acc: vec4f,
    nacc: vec3f,
    // Second pass: accumulated opacity, and where it reached the goal.
    a_acc: f32,
    found: bool,
    found_t: f32,
    n: u32,
};

// One piece (`reach`: the second pass's opacity only). Returns true when the ray stops.
fn piece(st: ptr<function, Pieces>, tr: ptr<function, Tracker>, reach: bool, goal: f32, t: f32, c: vec4f, a: f32,
         p: vec3f, d: vec3f) -> bool {
    if reach {
        (*st).a_acc += (1.0 - (*st).a_acc) * a;
        if (*st).a_acc >= goal {
            (*st).found = true;
            (*st).found_t = t;
            return true;
        }
        return false;
    }
    if a > 0.0 {
        var rgb = c.rgb / c.a;
        let w = (1.0 - (*st).acc.a) * a;
        if flag(SHADED) {
            let nrm = normal_at(p, d);
            if flag(DEFERRED) { (*st).nacc += w * nrm; } else { rgb = shade(nrm, d, rgb); }
        }
        (*st).acc = vec4f((*st).acc.rgb + w * rgb, (*st).acc.a + w);
        cut_add(t, w * rgb, w);
    }
    push(tr, t, a, (*st).acc.a);
    return (*st).acc.a >= P.thr.z;
}

// The pre-integrated march, as the SIMD kernel's `pieces`: the first sample of an empty cell is
// still taken, and after a jump the sample before the next one is taken again.
fn pieces(r: Ray, reach: bool, goal: f32, tr: ptr<function, Tracker>) -> Pieces {
    var st = Pieces(vec4f(0.0), vec3f(0.0), 0.0, false, 0.0, 0u);
    var k = 0.0;
    var prev_v = 0.0;
    var prev_ok = false;
    var last_t = 0.0;
    var last_v = 0.0;
    var rest = false;
    loop {
        let t = t_of(r, k);
        if t >= r.t1 { break; }
        let p = r.o + r.d * t;
        let next = skip_to(r, p, t, k);
        st.n++;
        let v = sample(p);
        let first = k == 0.0;
        let t_prev = t_of(r, k - 1.0);
        if !first && !prev_ok {
            st.n++;
            prev_v = sample(r.o + r.d * t_prev);
        }
        let front = select(prev_v, v, first);
        let c = pair(front, v);
        let a = select(c.a, 1.0 - sqrt(1.0 - c.a), first);
        let tc = piece_at(front, v, c.a, select(t_prev, r.t0, first), t);
        if piece(&st, tr, reach, goal, tc, c, a, r.o + r.d * tc, r.d) {
            return st;
        }
        if next > k + 1.0 {
            // The pieces a jump passes lie in one empty cell; the first still counts.
            if !reach { push(tr, (t + min(t_of(r, k + 1.0), r.t1)) * 0.5, 0.0, st.acc.a); }
            prev_ok = false;
            rest = false;
            k = next;
        } else {
            prev_v = v;
            prev_ok = true;
            last_t = t;
            last_v = v;
            rest = true;
            k += 1.0;
        }
    }
    if rest {
        // The rest of the ray past the last sample, at its value.
        let c = pair(last_v, last_v);
        let a = piece_alpha(c.a, (r.t1 - last_t) / V.depth.w);
        let tc = piece_at(last_v, last_v, c.a, last_t, r.t1);
        let _stop = piece(&st, tr, reach, goal, tc, c, a, r.o + r.d * tc, r.d);
    }
    return st;
}

fn front_to_back(r: Ray) -> RayOut {
    var acc = vec4f(0.0);
    var nacc = vec3f(0.0);
    var tr = Tracker(false, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, false, 0.0, false, 0.0);
    var k = 0.0;
    var n = 0u;
    if flag(PREINT) {
        let st = pieces(r, false, 0.0, &tr);
        acc = st.acc;
        nacc = st.nacc;
        n = st.n;
    }
    loop {
        if flag(PREINT) { break; }
        let t = t_of(r, k);
        if t >= r.t1 { break; }
        let p = r.o + r.d * t;
        let next = skip_to(r, p, t, k);
        if next >= 0.0 {
            // A skipped cell is a run of zero-opacity samples: its first one still counts.
            push(&tr, t, 0.0, acc.a);
            k = next;
            continue;
        }
        n++;
        let c = textureLoad(lut, vec2i(lut_index(sample(p)), 0), 0);
        if c.a > 0.0 {
            var rgb = c.rgb;
            let w = (1.0 - acc.a) * c.a;
            if flag(SHADED) {
                let nrm = normal_at(p, r.d);
                if flag(DEFERRED) { nacc += w * nrm; } else { rgb = shade(nrm, r.d, rgb); }
            }
            acc = vec4f(acc.rgb + w * rgb, acc.a + w);
            cut_add(t, w * rgb, w);
        }
        push(&tr, t, c.a, acc.a);
        if acc.a >= P.thr.z { break; }
        k += 1.0;
    }
    let has = acc.a >= P.thr.w;
    let h = P.cfg.z;
    var depth_t = tr.exit_t;
    var found = tr.has_entry;
    switch h {
        case H_ENTRY: { depth_t = tr.entry_t; }
        case H_EXIT: { depth_t = tr.exit_t; }
        case H_MIDPOINT: { depth_t = (tr.entry_t + tr.exit_t) * 0.5; }
        case H_PEAK: { depth_t = tr.peak_t; }
        case H_THRESHOLD: {
            depth_t = select(tr.exit_t, tr.crossed_t, tr.crossed);
            found = tr.crossed || tr.has_entry;
        }
        case H_GRADIENT: { depth_t = tr.grad_t; found = tr.has_grad; }
        default: {
            if has {
                var goal = P.thr.y * acc.a;
                if h == H_ENTRY_EXIT_MEAN {
                    goal = (select(0.0, tr.entry_acc, tr.has_entry) + acc.a) * 0.5;
                }
                var s = vec3f(0.0);
                if flag(PREINT) {
                    var unused = tr;
                    let st = pieces(r, true, goal, &unused);
                    s = vec3f(st.found_t, select(0.0, 1.0, st.found), f32(st.n));
                } else {
                    s = second_pass(r, goal);
                }
                n += u32(s.z);
                depth_t = select(tr.exit_t, s.x, s.y > 0.5);
                found = s.y > 0.5 || tr.has_entry;
            }
        }
    }
    return RayOut(acc, depth_t, has && found, n, nacc);
}

// Maximum intensity projection (no skipping: the maximum may sit in a cell the TF hides).
fn mip(r: Ray) -> RayOut {
    var best = -3.4e38;
    var best_t = r.t0;
    var k = 0.0;
    var n = 0u;
    loop {
        let t = t_of(r, k);
        if t >= r.t1 { break; }
        n++;
        let v = sample(r.o + r.d * t);
        if v > best {
            best = v;
            best_t = t;
        }
        k += 1.0;
    }
    if n == 0u { return RayOut(vec4f(0.0), 0.0, false, 0u, vec3f(0.0)); }
    let li = lut_index(best);
    let a = textureLoad(lut, vec2i(li, 1), 0).r;
    let c = textureLoad(lut, vec2i(li, 0), 0);
    return RayOut(vec4f(c.rgb * a, a), best_t, a >= P.thr.w, n, vec3f(0.0));
}

fn to_u8(c: f32) -> u32 {
    return u32(floor(clamp(c, 0.0, 1.0) * 255.0 + 0.5));
}

fn clip_row(p: vec3f, row: vec4f) -> f32 {
    return dot(p, row.xyz) + row.w;
}

// The depth code of the point at `t`: window z, normalized to the depth range and quantized.
fn depth_code(r: Ray, t: f32) -> u32 {
    let p = r.o + r.d * t;
    let z = clip_row(p, V.clip_z) / clip_row(p, V.clip_w);
    let span = V.depth.y - V.depth.x;
    let dn = clamp(select(0.0, (z - V.depth.x) / span, span > 0.0), 0.0, 1.0);
    return u32(floor(dn * V.depth.z + 1.5));
}

@compute @workgroup_size(8, 8)
fn main(@builtin(global_invocation_id) gid: vec3u, @builtin(local_invocation_index) li: u32) {
    let w = P.cfg.x;
    let h = P.cfg.y;
    let inside = gid.x < w && gid.y < h;
    var hit = false;
    var res = RayOut(vec4f(0.0), 0.0, false, 0u, vec3f(0.0));
    var r: Ray;
    if inside {
        // Ray setup (thesis Algorithm 2) exactly as the SIMD packets do it, in f32.
        let u = 2.0 * ((V.viewport.x + f32(gid.x) + 0.5) - V.viewport.x) / V.viewport.z - 1.0;
        let v = 2.0 * ((V.viewport.y + V.viewport.w - f32(gid.y) - 0.5) - V.viewport.y) / V.viewport.w - 1.0;
        let near = u * V.inv[0] + v * V.inv[1] + V.inv[3];
        let far = near + V.inv[2];
        let o = near.xyz / near.w;
        let d = normalize(far.xyz / far.w - o);
        // Slab test, robust to rays parallel to a face.
        var t0 = 0.0;
        var t1 = 3.4e38;
        for (var a = 0; a < 3; a++) {
            if d[a] == 0.0 {
                if o[a] < P.lo[a] || o[a] > P.hi[a] { t1 = -1.0; }
            } else {
                let inv = 1.0 / d[a];
                let ta = (P.lo[a] - o[a]) * inv;
                let tb = (P.hi[a] - o[a]) * inv;
                t0 = max(t0, min(ta, tb));
                t1 = min(t1, max(ta, tb));
            }
        }
        hit = t1 > t0;
        r = Ray(o, d, t0, t1);
        if hit {
            if flag(MIP) {
                res = mip(r);
            } else {
                cut_begin(r, gid.y * w + gid.x);
                res = front_to_back(r);
                cut_end();
            }
        }
    }
    if inside {
        let i = gid.y * w + gid.x;
        var color = 0u;
        var code = 0u;
        if hit {
            color = to_u8(res.rgba.r) | (to_u8(res.rgba.g) << 8u) | (to_u8(res.rgba.b) << 16u)
                | (to_u8(res.rgba.a) << 24u);
            if res.has_depth {
                code = depth_code(r, res.depth_t);
            }
        }
        out_color[i] = color;
        out_depth[i] = code;
        if flag(DEFERRED) {
            // The mean normal: the weighted sum over the ray's opacity.
            out_normal[i] = select(0u, encode_normal(res.normal / max(res.rgba.a, 1e-6)), hit);
        }
        if hit {
            atomicAdd(&wg_covered, 1u);
            if !res.has_depth { atomicAdd(&wg_holes, 1u); }
        }
        atomicAdd(&wg_samples, res.samples);
    }
    workgroupBarrier();
    if li == 0u {
        atomicAdd(&stats[0], atomicLoad(&wg_covered));
        atomicAdd(&stats[1], atomicLoad(&wg_holes));
        let s = atomicLoad(&wg_samples);
        let old = atomicAdd(&stats[2], s);
        if old > 0xffffffffu - s { atomicAdd(&stats[3], 1u); }
    }
}
