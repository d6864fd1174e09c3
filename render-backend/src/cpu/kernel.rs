//! The packet traversal (thesis Algorithms 4–8), generic over the vector type. It mirrors the
//! reference ray caster operation by operation — same sample grid, same lerp order, same LUT
//! indexing, same heuristic state machine — so that the two agree to rounding.

use super::cut::{LaneCut, LayerScratch, Layering};
use super::simd::{Simd, MAX_LANES};
use crate::grid::{MacroGrid, COARSE};
use crate::raycast::{Compositing, Gradient, Interp, RenderSettings, HOLE_ALPHA};
use crate::tf::Lut;
use crate::volume::{Volume, VoxelData};
use reprojection::DepthHeuristic;

/// The transfer function, structure of arrays, for gathers.
pub(crate) struct LutSoa {
    /// The same entries as rows, for [`Simd::gather4`].
    pub rgba: Vec<[f32; 4]>,
    pub r: Vec<f32>,
    pub g: Vec<f32>,
    pub b: Vec<f32>,
    pub a_raw: Vec<f32>,
    pub pairs: Option<PairSoa>,
}

/// The pre-integrated table, structure of arrays: entry `front · size + back`.
pub(crate) struct PairSoa {
    pub size: usize,
    pub r: Vec<f32>,
    pub g: Vec<f32>,
    pub b: Vec<f32>,
    pub a: Vec<f32>,
    /// [`crate::tf::PairTable::at`].
    pub at: Vec<f32>,
}

impl LutSoa {
    pub fn new(lut: &Lut) -> Self {
        let ch = |k: usize| lut.rgba.iter().map(|e| e[k]).collect();
        let pairs = lut.pairs.as_ref().map(|p| {
            let ch = |k: usize| p.rgba.iter().map(|e| e[k]).collect();
            PairSoa { size: p.size, r: ch(0), g: ch(1), b: ch(2), a: ch(3), at: p.at.clone() }
        });
        Self { rgba: lut.rgba.clone(), r: ch(0), g: ch(1), b: ch(2), a_raw: lut.alpha_raw.clone(), pairs }
    }

    pub fn bytes(&self) -> usize {
        self.r.len() * 8 * 4 + self.pairs.as_ref().map_or(0, |p| p.a.len() * 4 * 5)
    }
}

/// Voxel data as the gathers read it, in its stored type.
#[derive(Clone, Copy)]
pub(crate) enum Voxels<'a> {
    U8(&'a [u8]),
    /// u16 voxels viewed as bytes.
    U16(&'a [u8]),
    F32(&'a [f32]),
}

impl<'a> Voxels<'a> {
    pub fn of(vol: &'a Volume) -> Self {
        match &vol.data {
            VoxelData::U8(v) => Voxels::U8(v),
            VoxelData::U16(v) => Voxels::U16(bytemuck::cast_slice(v)),
            VoxelData::F32(v) => Voxels::F32(v),
        }
    }

    /// Raw values at voxel `idx` and `idx + 1` (the x neighbour), as f32. The second value is
    /// only ever weighted by 0 when `idx` is the last voxel of a row, but is always finite.
    #[inline(always)]
    fn pair<S: Simd>(self, s: S, idx: S::I, m: S::M) -> (S::F, S::F) {
        match self {
            Voxels::U8(bytes) => {
                let byte = s.splat_i(0xff);
                if !s.any(s.and(m, s.igt(idx, s.splat_i(bytes.len() as i32 - 4)))) {
                    // Away from the last three voxels, both neighbours are the low two bytes.
                    let g = s.gather_u32(bytes, idx, m);
                    return (s.to_f(s.iand(g, byte)), s.to_f(s.iand(s.shr(g, s.splat_i(8)), byte)));
                }
                // One 32-bit gather fetches both neighbours: read at base ≤ idx, shift down.
                let base = s.imin(idx, s.splat_i(bytes.len() as i32 - 4));
                let shift = s.imul(s.iadd(idx, s.imul(base, s.splat_i(-1))), s.splat_i(8));
                let g = s.gather_u32(bytes, base, m);
                let v0 = s.iand(s.shr(g, shift), byte);
                let v1 = s.iand(s.shr(g, s.iadd(shift, s.splat_i(8))), byte);
                (s.to_f(v0), s.to_f(v1))
            }
            Voxels::U16(bytes) => {
                let n = (bytes.len() / 2) as i32;
                let half = s.splat_i(0xffff);
                if !s.any(s.and(m, s.igt(idx, s.splat_i(n - 2)))) {
                    let g = s.gather_u32(bytes, s.iadd(idx, idx), m);
                    return (s.to_f(s.iand(g, half)), s.to_f(s.shr(g, s.splat_i(16))));
                }
                let base = s.imin(idx, s.splat_i(n - 2));
                let shift = s.imul(s.iadd(idx, s.imul(base, s.splat_i(-1))), s.splat_i(16));
                let g = s.gather_u32(bytes, s.imul(base, s.splat_i(2)), m);
                let v0 = s.iand(s.shr(g, shift), half);
                let v1 = s.iand(s.shr(g, s.iadd(shift, s.splat_i(16))), half);
                (s.to_f(v0), s.to_f(v1))
            }
            Voxels::F32(v) => {
                let next = s.imin(s.iadd(idx, s.splat_i(1)), s.splat_i(v.len() as i32 - 1));
                (s.gather(v, idx, m), s.gather(v, next, m))
            }
        }
    }
}

/// Everything a packet needs, prepared once per frame.
pub(crate) struct Scene<'a> {
    pub voxels: Voxels<'a>,
    pub lut: &'a LutSoa,
    pub grid: Option<&'a MacroGrid>,
    pub settings: &'a RenderSettings,
    pub dt: f32,
    pub vscale: [f32; 3],
    pub voff: [f32; 3],
    pub dim_max: [f32; 3],
    pub dim_max_i: [i32; 3],
    pub stride: [i32; 3],
    pub norm: (f32, f32),
    pub voxel: [f32; 3],
    pub lo: [f32; 3],
    pub hi: [f32; 3],
    /// A brick's voxels start here in the whole volume's voxel coordinates (integers): a
    /// sample's coordinate is the whole volume's minus this, which is exact, so bricks sample
    /// exactly where one node does and agree on which brick owns a sample.
    pub origin: Option<[f32; 3]>,
    /// Multi-layer frames: where rays are cut (none: one layer).
    pub cut: Option<LaneCut<'a>>,
    /// Whether empty space is skipped a coarse cell at a time where one is empty
    /// ([`crate::grid::COARSE`]), or only a macro cell at a time.
    pub coarse: bool,
    /// The u8 voxels' neighbourhoods ([`super::cubes`]), for trilinear samples.
    pub cubes: Option<&'a [u64]>,
    /// The settings' gradient taps, for [`Scene::shade`].
    pub taps: GradientTaps,
}

impl<'a> Scene<'a> {
    pub fn new(vol: &'a Volume, lut: &'a LutSoa, grid: Option<&'a MacroGrid>, settings: &'a RenderSettings) -> Self {
        Self::brick(vol, vol, None, lut, grid, settings)
    }

    /// Rays and steps of `geometry` (the whole volume), voxels (and `grid`) of `data`, which
    /// starts at `origin` in `geometry`'s voxels.
    pub fn brick(
        geometry: &Volume,
        data: &'a Volume,
        origin: Option<[f32; 3]>,
        lut: &'a LutSoa,
        grid: Option<&'a MacroGrid>,
        settings: &'a RenderSettings,
    ) -> Self {
        let (vscale, voff) = geometry.voxel_transform();
        let e = geometry.extent();
        let g = geometry.dims;
        let d = data.dims;
        Self {
            voxels: Voxels::of(data),
            lut,
            grid,
            settings,
            dt: settings.step(geometry),
            vscale,
            voff,
            dim_max: std::array::from_fn(|a| (d[a] - 1) as f32),
            dim_max_i: std::array::from_fn(|a| d[a] as i32 - 1),
            stride: [1, d[0] as i32, (d[0] * d[1]) as i32],
            norm: data.normalization(),
            voxel: std::array::from_fn(|a| (e[a] / g[a] as f64) as f32),
            lo: geometry.box_min().as_vec3().to_array(),
            hi: geometry.box_max().as_vec3().to_array(),
            origin,
            cut: None,
            coarse: true,
            cubes: None,
            taps: GradientTaps::of(settings.gradient),
        }
    }

    /// Cuts every ray's contributions this way (multi-layer frames and their probe).
    pub fn with_cut(self, cut: LaneCut<'a>) -> Self {
        Self { cut: Some(cut), ..self }
    }
}

/// What a worker reuses from packet to packet.
#[derive(Default)]
pub(crate) struct Scratch {
    pub record: OpacityRecord,
    pub layers: LayerScratch,
}

/// A packet of rays in SoA layout: origins, directions and their box interval.
#[derive(Clone, Copy)]
pub(crate) struct Packet<S: Simd> {
    pub o: [S::F; 3],
    pub d: [S::F; 3],
    pub t0: S::F,
    pub t1: S::F,
    pub hit: S::M,
}

/// What a brick is asked of a packet's rays ([`Scene::trace_partial`]).
pub(crate) struct PartialAsk<S: Simd> {
    /// The first sample index, per lane.
    pub k0: S::F,
    /// The opacity in front of the brick.
    pub a_in: S::F,
    /// The opacity whose crossing is noted (NaN: none).
    pub target: S::F,
    /// The brick's owned box in the data's voxel coordinates, half open.
    pub owned: [[f32; 2]; 3],
}

/// A packet's parts of its rays in one brick, lanes as traced.
pub(crate) struct PartialLanes<S: Simd> {
    rgba: [S::F; 4],
    normal: [S::F; 3],
    tr: Tracker<S>,
    terminated: S::M,
    samples: S::F,
    /// Each lane's opacity steps from its own target ([`crate::sortlast::Partial::own`]).
    own: [Option<crate::sortlast::OwnSteps>; MAX_LANES],
}

impl<S: Simd> PartialLanes<S> {
    /// The parts of lanes `hit` (whose ray meets the volume's box) and `reached` (that meet
    /// the brick's box too; the others hit and have nothing, as the reference reports them).
    pub fn unpack(&self, s: S, hit: u32, reached: u32) -> [crate::sortlast::Partial; MAX_LANES] {
        let a = |v: S::F| s.to_array(v);
        let (rgba, normal) = (self.rgba.map(a), self.normal.map(a));
        let tr = &self.tr;
        let (entry_t, entry_acc, exit_t) = (a(tr.entry_t), a(tr.entry_acc), a(tr.exit_t));
        let (peak_a, peak_t, grad_v, grad_t) = (a(tr.peak_a), a(tr.peak_t), a(tr.grad_v), a(tr.grad_t));
        let (crossed_t, samples) = (a(tr.crossed_t), a(self.samples));
        let (entry, grad, crossed, terminated) =
            (s.bits(tr.has_entry), s.bits(tr.has_grad), s.bits(tr.crossed), s.bits(self.terminated));
        std::array::from_fn(|k| {
            let on = |bits: u32| bits & (1 << k) != 0;
            if !on(hit) || !on(reached) {
                return crate::sortlast::Partial { hit: on(hit), ..Default::default() };
            }
            crate::sortlast::Partial {
                hit: true,
                rgba: [rgba[0][k], rgba[1][k], rgba[2][k], rgba[3][k]],
                normal: [normal[0][k], normal[1][k], normal[2][k]],
                entry: on(entry).then_some((entry_t[k], entry_acc[k])),
                exit: on(entry).then_some(exit_t[k]),
                peak: on(entry).then_some((peak_a[k], peak_t[k])),
                gradient: on(grad).then_some((grad_v[k], grad_t[k])),
                crossed: on(crossed).then_some(crossed_t[k]),
                terminated: on(terminated),
                samples: samples[k] as u32,
                own: self.own[k],
            }
        })
    }
}

pub(crate) struct PacketResult<S: Simd> {
    pub rgba: [S::F; 4],
    pub depth_t: S::F,
    pub has_depth: S::M,
    pub samples: u32,
    /// Deferred shading's opacity-weighted normal (zero when lit here).
    pub normal: [S::F; 3],
    /// The plain march's steps and the lanes busy in them ([`March`]; 0 on the other marches).
    pub steps: u64,
    pub busy: u64,
}

struct Step<S: Simd> {
    t: S::F,
    p: [S::F; 3],
    empty: S::M,
    k_skip: S::F,
    m: S::M,
}

/// The depth-heuristic state machine of [`crate::raycast::DepthTracker`], lane-wise.
#[derive(Clone, Copy)]
struct Tracker<S: Simd> {
    has_entry: S::M,
    entry_t: S::F,
    entry_acc: S::F,
    exit_t: S::F,
    peak_a: S::F,
    peak_t: S::F,
    grad_v: S::F,
    grad_t: S::F,
    has_grad: S::M,
    prev_a: S::F,
    crossed: S::M,
    crossed_t: S::F,
    need: Needs,
}

/// The parts of [`Tracker`]'s state a heuristic reads: the rest is not kept, which saves a
/// dozen lane operations a sample. The state kept is the same as when all is kept.
#[derive(Clone, Copy)]
struct Needs {
    entry: bool,
    exit: bool,
    peak: bool,
    grad: bool,
    cross: bool,
}

impl Needs {
    fn of(h: DepthHeuristic) -> Self {
        use DepthHeuristic::*;
        Needs {
            entry: matches!(h, Entry | Midpoint | EntryExitMean),
            exit: matches!(h, Exit | Midpoint | Threshold | RelativeThreshold | EntryExitMean),
            peak: h == Peak,
            grad: h == Gradient,
            cross: h == Threshold,
        }
    }
}

impl<S: Simd> Tracker<S> {
    fn new(s: S, h: DepthHeuristic) -> Self {
        let (z, f) = (s.splat(0.0), s.from_bits(0));
        Self {
            need: Needs::of(h),
            has_entry: f,
            entry_t: z,
            entry_acc: z,
            exit_t: z,
            peak_a: z,
            peak_t: z,
            grad_v: z,
            grad_t: z,
            has_grad: f,
            prev_a: z,
            crossed: f,
            crossed_t: z,
        }
    }

    /// Keeps everything: a brick's part reports every heuristic's state.
    fn all(s: S) -> Self {
        let need = Needs { entry: true, exit: true, peak: true, grad: true, cross: true };
        Self { need, ..Self::new(s, DepthHeuristic::Entry) }
    }

    /// Lanes `lanes` start a new ray: their state as [`Self::new`] makes it.
    #[inline(always)]
    fn reset(&mut self, s: S, lanes: S::M) {
        let z = s.splat(0.0);
        for v in [
            &mut self.entry_t,
            &mut self.entry_acc,
            &mut self.exit_t,
            &mut self.peak_a,
            &mut self.peak_t,
            &mut self.grad_v,
            &mut self.grad_t,
            &mut self.prev_a,
            &mut self.crossed_t,
        ] {
            *v = s.select(lanes, z, *v);
        }
        for m in [&mut self.has_entry, &mut self.has_grad, &mut self.crossed] {
            *m = s.andnot(*m, lanes);
        }
    }

    /// A sample before a brick, on lanes `m`: only the next gradient reads it.
    #[inline(always)]
    fn before(&mut self, s: S, m: S::M, alpha: S::F) {
        if self.need.grad {
            self.prev_a = s.select(m, alpha, self.prev_a);
        }
    }

    #[inline(always)]
    fn push(&mut self, s: S, m: S::M, t: S::F, alpha: S::F, acc: S::F, threshold: S::F) {
        let zero = s.splat(0.0);
        let vis = s.and(m, s.gt(alpha, zero));
        let need = self.need;
        if need.entry {
            let first = s.andnot(vis, self.has_entry);
            self.entry_t = s.select(first, t, self.entry_t);
            self.entry_acc = s.select(first, acc, self.entry_acc);
        }
        self.has_entry = s.or(self.has_entry, vis);
        if need.exit {
            self.exit_t = s.select(vis, t, self.exit_t);
        }
        if need.peak {
            let peak = s.and(vis, s.gt(alpha, self.peak_a));
            self.peak_a = s.select(peak, alpha, self.peak_a);
            self.peak_t = s.select(peak, t, self.peak_t);
        }
        if need.grad {
            let d = s.sub(alpha, self.prev_a);
            let g = s.max(d, s.sub(zero, d));
            let grad = s.and(m, s.gt(g, self.grad_v));
            self.grad_v = s.select(grad, g, self.grad_v);
            self.grad_t = s.select(grad, t, self.grad_t);
            self.has_grad = s.or(self.has_grad, grad);
            self.prev_a = s.select(m, alpha, self.prev_a);
        }
        if need.cross {
            let cross = s.andnot(s.and(m, s.ge(acc, threshold)), self.crossed);
            self.crossed_t = s.select(cross, t, self.crossed_t);
            self.crossed = s.or(self.crossed, cross);
        }
    }
}

/// The first pass's (t, accumulated opacity) after every step that sampled, lanes as stored.
/// The two-pass heuristics want the first sample where the opacity reaches a share of the
/// ray's total; marching the ray again recomputes the same sums in the same order
/// (a + (1 − a)·α is the first pass's a + w), so reading them back is exact and needs no
/// samples. Opacity changes only at sampled steps, so the first record at or above the target
/// is the sample the second march would stop at.
#[derive(Default)]
pub(crate) struct OpacityRecord {
    steps: Vec<[[f32; MAX_LANES]; 2]>,
}

impl OpacityRecord {
    /// (t, found) of the first recorded step at which lanes `lanes` reach `target`, and the
    /// samples this took (none). `from`: where each lane's ray begins in the record (a
    /// [`Stream`]'s lanes start rays at different steps); None: all at the first.
    #[inline(always)]
    fn reach<S: Simd>(&self, s: S, target: S::F, lanes: S::M, from: Option<S::F>) -> (S::F, S::M, u32) {
        let (mut found_t, mut found) = (s.splat(0.0), s.from_bits(0));
        let all = s.bits(lanes);
        let mut first = 0;
        if let Some(f) = from {
            // No closure: it would be compiled without the path's target features.
            let f = s.to_array(f);
            first = usize::MAX;
            for (k, &start) in f.iter().enumerate().take(S::LANES) {
                if all & (1 << k) != 0 {
                    first = first.min(start as usize);
                }
            }
        }
        for (i, [t, acc]) in self.steps.iter().enumerate().skip(first) {
            let mine = match from {
                None => lanes,
                Some(f) => s.and(lanes, s.le(f, s.splat(i as f32))),
            };
            let hit = s.andnot(s.and(mine, s.ge(s.load(acc), target)), found);
            found_t = s.select(hit, s.load(t), found_t);
            found = s.or(found, hit);
            if s.bits(found) == all {
                break;
            }
        }
        (found_t, found, 0)
    }

    /// Drops the steps before `keep`.
    fn forget(&mut self, keep: usize) {
        self.steps.drain(..keep.min(self.steps.len()));
    }
}

/// Lanes' place in the plain march, and the work it did.
#[derive(Clone, Copy)]
pub(crate) struct March<S: Simd> {
    /// The next sample index, per lane.
    k: S::F,
    /// Lanes still marching.
    active: S::M,
    /// Where each lane next reads the grid ([`Scene::step`]).
    check: S::F,
    pub samples: u32,
    /// Steps taken, and the lanes that marched in them (summed): the lanes' occupancy.
    pub steps: u64,
    pub busy: u64,
}

impl<S: Simd> March<S> {
    fn start(s: S, lanes: S::M) -> Self {
        let (k, check) = (s.splat(0.0), s.splat(f32::NEG_INFINITY));
        Self { k, active: lanes, check, samples: 0, steps: 0, busy: 0 }
    }
}

/// Where the plain march records its opacities, while `on`, for the two-pass heuristics.
struct Recorder<'r, S: Simd> {
    record: &'r mut OpacityRecord,
    on: bool,
    /// Recording stops once every lane's opacity is past this.
    done_at: S::F,
}

/// A packet whose lanes take a new pixel when their ray ends or goes opaque, so that it does
/// not idle on its slowest ray: the plain march's state, lane by lane ([`Scene::refills`]).
/// Every lane's arithmetic is the plain packet's, so each pixel comes out bit for bit the same.
pub(crate) struct Stream<S: Simd> {
    pub r: Packet<S>,
    sink: Composite<'static, S>,
    pub at: March<S>,
    /// The two-pass heuristics: where each lane's ray begins in the opacity record (an index,
    /// exact in f32: the record holds a tile's steps at most), and whether it records.
    start: S::F,
    recording: bool,
}

/// A bilinear read of the pair table: the lower-left entry, the other three beside it, and the
/// weights of the upper neighbours.
pub(crate) struct Bilerp<S: Simd> {
    i00: S::I,
    n: i32,
    fx: S::F,
    fy: S::F,
    /// The table's opacity here (before a piece's length adjusts it).
    a: S::F,
}

impl<S: Simd> Bilerp<S> {
    /// One channel, along `back` then `front`, as [`crate::tf::PairTable::lookup`] interpolates.
    #[inline(always)]
    fn read(&self, s: S, ch: &[f32], m: S::M) -> S::F {
        let i01 = s.iadd(self.i00, s.splat_i(1));
        let i10 = s.iadd(self.i00, s.splat_i(self.n));
        let i11 = s.iadd(i10, s.splat_i(1));
        let lo = lerp(s, s.gather(ch, self.i00, m), s.gather(ch, i01, m), self.fy);
        let hi = lerp(s, s.gather(ch, i10, m), s.gather(ch, i11, m), self.fy);
        lerp(s, lo, hi, self.fx)
    }
}

/// One piece on lanes `m`: where it sits, `t` ([`Scene::piece_at`]), where its table entry is
/// read, its opacity `a` for its length, and the position `p` (at `t`) it is shaded at, on rays
/// of direction `d`.
struct Piece<'b, S: Simd> {
    m: S::M,
    t: S::F,
    at: &'b Bilerp<S>,
    a: S::F,
    p: [S::F; 3],
    d: [S::F; 3],
}

/// What the pre-integrated march hands each piece to: the first pass composites, the second
/// accumulates opacity until it reaches its target.
trait PieceSink<S: Simd> {
    /// Returns the lanes that stop.
    fn piece(&mut self, sc: &Scene, s: S, pc: Piece<S>) -> S::M;
    /// The first of a run of transparent pieces a jump passes, at its midpoint `t`.
    fn skipped(&mut self, s: S, m: S::M, t: S::F);
}

/// The first pass: front-to-back compositing with the depth heuristic's state, and the layer
/// cut where the frame has layers.
struct Composite<'x, S: Simd> {
    acc: [S::F; 4],
    nacc: [S::F; 3],
    tr: Tracker<S>,
    et: S::F,
    thr: S::F,
    layers: Option<Layering<'x, S>>,
}

impl<S: Simd> Composite<'_, S> {
    /// Nothing composited yet, and no layer cut.
    #[inline(always)]
    fn new(s: S, st: &RenderSettings) -> Self {
        let zero = s.splat(0.0);
        Composite {
            acc: [zero; 4],
            nacc: [zero; 3],
            tr: Tracker::new(s, st.heuristic),
            et: s.splat(st.early_termination),
            thr: s.splat(st.threshold),
            layers: None,
        }
    }
}

impl<S: Simd> PieceSink<S> for Composite<'_, S> {
    #[inline(always)]
    fn piece(&mut self, sc: &Scene, s: S, pc: Piece<S>) -> S::M {
        let Piece { m, t, at, a, p, d } = pc;
        let Some(pairs) = &sc.lut.pairs else { return m };
        let lit = s.and(m, s.gt(a, s.splat(0.0)));
        if s.any(lit) {
            // Premultiplied in the table: straight by the table's own (unadjusted) opacity.
            let inv = s.div(s.splat(1.0), s.select(lit, at.a, s.splat(1.0)));
            let rgb = [
                s.mul(at.read(s, &pairs.r, lit), inv),
                s.mul(at.read(s, &pairs.g, lit), inv),
                s.mul(at.read(s, &pairs.b, lit), inv),
            ];
            let (rgb, n) = sc.shade(s, p, d, rgb, lit);
            let before = self.acc;
            let w = s.mul(s.sub(s.splat(1.0), self.acc[3]), a);
            for c in 0..3 {
                self.acc[c] = s.select(lit, s.add(self.acc[c], s.mul(w, rgb[c])), self.acc[c]);
            }
            if sc.settings.deferred() {
                for c in 0..3 {
                    self.nacc[c] = s.select(lit, s.add(self.nacc[c], s.mul(w, n[c])), self.nacc[c]);
                }
            }
            self.acc[3] = s.select(lit, s.add(self.acc[3], w), self.acc[3]);
            if let Some(l) = &mut self.layers {
                l.add(s, lit, t, &before, &self.acc);
            }
        }
        self.tr.push(s, m, t, a, self.acc[3], self.thr);
        s.and(m, s.ge(self.acc[3], self.et))
    }

    #[inline(always)]
    fn skipped(&mut self, s: S, m: S::M, t: S::F) {
        self.tr.push(s, m, t, s.splat(0.0), self.acc[3], self.thr);
    }
}

/// The second pass of the two-pass heuristics: where accumulated opacity reaches `target`.
struct Reach<S: Simd> {
    a_acc: S::F,
    target: S::F,
    found_t: S::F,
    found: S::M,
}

impl<S: Simd> PieceSink<S> for Reach<S> {
    #[inline(always)]
    fn piece(&mut self, _: &Scene, s: S, pc: Piece<S>) -> S::M {
        let Piece { m, t, a, .. } = pc;
        self.a_acc = s.select(m, s.add(self.a_acc, s.mul(s.sub(s.splat(1.0), self.a_acc), a)), self.a_acc);
        let hit = s.and(m, s.ge(self.a_acc, self.target));
        self.found_t = s.select(hit, t, self.found_t);
        self.found = s.or(self.found, hit);
        hit
    }

    #[inline(always)]
    fn skipped(&mut self, _: S, _: S::M, _: S::F) {}
}

/// A sample position's coordinate on one axis, in voxels: the voxel below it and the next one
/// (clamped), with the weight of the next; nearest sampling reads `i0` alone.
#[derive(Clone, Copy)]
struct Axis<S: Simd> {
    i0: S::I,
    i1: S::I,
    f: S::F,
}

impl<S: Simd> Axis<S> {
    #[inline(always)]
    fn zero(s: S) -> Self {
        Axis { i0: s.splat_i(0), i1: s.splat_i(0), f: s.splat(0.0) }
    }
}

/// Which of [`Scene::shade`]'s −1, 0, +1 voxel coordinates each gradient tap reads on each axis
/// (`picks[j]`, for the first `n` taps). Central differences: +x, −x, +y, −y, +z, −z; smooth:
/// [`Gradient::corner`] 0 to 7.
pub(crate) struct GradientTaps {
    picks: [[usize; 3]; 8],
    n: usize,
}

impl GradientTaps {
    fn of(gradient: Gradient) -> Self {
        let mut picks = [[MID; 3]; 8];
        let n = match gradient {
            Gradient::Central => {
                for (j, pick) in picks.iter_mut().enumerate().take(6) {
                    pick[j / 2] = if j % 2 == 0 { PLUS } else { MINUS };
                }
                6
            }
            Gradient::Smooth => {
                for (c, pick) in picks.iter_mut().enumerate() {
                    *pick = Gradient::corner(c).map(|sg| if sg > 0.0 { PLUS } else { MINUS });
                }
                8
            }
        };
        GradientTaps { picks, n }
    }
}

/// Where a gradient tap sits on an axis: [`Scene::shade`]'s `axes[a]` holds −1, 0, +1 voxel.
const MINUS: usize = 0;
const MID: usize = 1;
const PLUS: usize = 2;

// No closures and no `array::from_fn` on the hot path: a closure is its own function, compiled
// without the path's target features, and the intrinsics inside it would not inline.

#[inline(always)]
fn lerp<S: Simd>(s: S, a: S::F, b: S::F, t: S::F) -> S::F {
    s.add(a, s.mul(s.sub(b, a), t))
}

#[inline(always)]
pub(crate) fn dot3<S: Simd>(s: S, a: [S::F; 3], b: [S::F; 3]) -> S::F {
    s.add(s.add(s.mul(a[0], b[0]), s.mul(a[1], b[1])), s.mul(a[2], b[2]))
}

#[inline(always)]
fn neg<S: Simd>(s: S, x: S::F) -> S::F {
    s.sub(s.splat(0.0), x)
}

/// x^n by squaring, as [`reprojection::shading::pow_int`] computes it.
#[inline(always)]
fn powi<S: Simd>(s: S, x: S::F, mut n: u32) -> S::F {
    let (mut r, mut b) = (s.splat(1.0), x);
    while n > 0 {
        if n & 1 == 1 {
            r = s.mul(r, b);
        }
        b = s.mul(b, b);
        n >>= 1;
    }
    r
}

impl Scene<'_> {
    #[inline(always)]
    fn voxel_coord<S: Simd>(&self, s: S, p: S::F, a: usize) -> S::F {
        let g = s.add(s.mul(p, s.splat(self.vscale[a])), s.splat(self.voff[a]));
        match self.origin {
            None => g,
            Some(o) => s.sub(g, s.splat(o[a])),
        }
    }

    /// Lanes whose sample at `p` lies in `owned` (voxel coordinates of the data, half open).
    #[inline(always)]
    fn owns<S: Simd>(&self, s: S, p: [S::F; 3], owned: &[[f32; 2]; 3]) -> S::M {
        let mut m = s.from_bits(u32::MAX);
        for a in 0..3 {
            let v = self.voxel_coord(s, p[a], a);
            m = s.and(m, s.and(s.ge(v, s.splat(owned[a][0])), s.lt(v, s.splat(owned[a][1]))));
        }
        m
    }

    #[inline(always)]
    fn norm<S: Simd>(&self, s: S, raw: S::F) -> S::F {
        s.add(s.mul(raw, s.splat(self.norm.0)), s.splat(self.norm.1))
    }

    /// Voxels `idx` and its x neighbour, normalized and blended by `fx`.
    #[inline(always)]
    fn lerp_x<S: Simd>(&self, s: S, idx: S::I, fx: S::F, m: S::M) -> S::F {
        let (a, b) = self.voxels.pair(s, idx, m);
        lerp(s, self.norm(s, a), self.norm(s, b), fx)
    }

    /// Normalized value at object-space `p`, as [`crate::Volume`]'s samplers compute it.
    #[inline(always)]
    fn sample<S: Simd>(&self, s: S, p: [S::F; 3], m: S::M) -> S::F {
        self.sample_at(s, [self.axis(s, p[0], 0), self.axis(s, p[1], 1), self.axis(s, p[2], 2)], m)
    }

    /// Object-space coordinate `x` on axis `a`, in voxels of the filter.
    #[inline(always)]
    fn axis<S: Simd>(&self, s: S, x: S::F, a: usize) -> Axis<S> {
        match self.settings.interp {
            Interp::Nearest => {
                let r = s.max(s.floor(s.add(self.voxel_coord(s, x, a), s.splat(0.5))), s.splat(0.0));
                let i = s.imin(s.to_i(r), s.splat_i(self.dim_max_i[a]));
                Axis { i0: i, i1: i, f: s.splat(0.0) }
            }
            Interp::Trilinear => {
                let c = s.min(s.max(self.voxel_coord(s, x, a), s.splat(0.0)), s.splat(self.dim_max[a]));
                let fl = s.floor(c);
                let i0 = s.to_i(fl);
                let i1 = s.imin(s.iadd(i0, s.splat_i(1)), s.splat_i(self.dim_max_i[a]));
                Axis { i0, i1, f: s.sub(c, fl) }
            }
        }
    }

    /// The sample at the voxel coordinates `[x, y, z]` ([`Self::axis`]).
    #[inline(always)]
    fn sample_at<S: Simd>(&self, s: S, [x, y, z]: [Axis<S>; 3], m: S::M) -> S::F {
        let i00 = self.index(s, x.i0, y.i0, z.i0);
        if self.settings.interp == Interp::Nearest {
            return self.norm(s, self.voxels.pair(s, i00, m).0);
        }
        let f = [x.f, y.f, z.f];
        if let Some(cubes) = self.cubes {
            // Rows (y, z), (y + 1, z), (y, z + 1), (y + 1, z + 1): two bytes each.
            let (near, far) = s.gather_u64(cubes, i00, m);
            let c00 = lerp(s, self.cube_byte(s, near, 0), self.cube_byte(s, near, 1), f[0]);
            let c10 = lerp(s, self.cube_byte(s, near, 2), self.cube_byte(s, near, 3), f[0]);
            let c01 = lerp(s, self.cube_byte(s, far, 0), self.cube_byte(s, far, 1), f[0]);
            let c11 = lerp(s, self.cube_byte(s, far, 2), self.cube_byte(s, far, 3), f[0]);
            return lerp(s, lerp(s, c00, c10, f[1]), lerp(s, c01, c11, f[1]), f[2]);
        }
        // i1 − i0 is 0 or 1, so the neighbours' offsets are masks, not products.
        let oy = s.iand(s.isub(y.i0, y.i1), s.splat_i(self.stride[1]));
        let oz = s.iand(s.isub(z.i0, z.i1), s.splat_i(self.stride[2]));
        let c00 = self.lerp_x(s, i00, f[0], m);
        let c10 = self.lerp_x(s, s.iadd(i00, oy), f[0], m);
        let c01 = self.lerp_x(s, s.iadd(i00, oz), f[0], m);
        let c11 = self.lerp_x(s, s.iadd(s.iadd(i00, oy), oz), f[0], m);
        lerp(s, lerp(s, c00, c10, f[1]), lerp(s, c01, c11, f[1]), f[2])
    }

    /// Byte `k` of each lane's 32-bit half of a cube, normalized.
    #[inline(always)]
    fn cube_byte<S: Simd>(&self, s: S, half: S::I, k: i32) -> S::F {
        self.norm(s, s.to_f(s.iand(s.shr(half, s.splat_i(8 * k)), s.splat_i(0xff))))
    }

    #[inline(always)]
    fn index<S: Simd>(&self, s: S, x: S::I, y: S::I, z: S::I) -> S::I {
        s.iadd(x, s.iadd(s.imul(y, s.splat_i(self.stride[1])), s.imul(z, s.splat_i(self.stride[2]))))
    }

    #[inline(always)]
    fn lut_index<S: Simd>(&self, s: S, v: S::F) -> S::I {
        self.entry(s, self.lut.rgba.len() as i32, v)
    }

    /// Blinn–Phong with a headlight from the settings' gradient, as the reference shades. When
    /// deferred, the color stays unlit and the normal comes back, turned toward the eye (zero
    /// where the gradient is undefined); lit here, the normal returned is not meant for use.
    #[inline(always)]
    fn shade<S: Simd>(&self, s: S, p: [S::F; 3], d: [S::F; 3], rgb: [S::F; 3], m: S::M) -> ([S::F; 3], [S::F; 3]) {
        let Some(sh) = self.settings.shading else { return (rgb, [s.splat(0.0); 3]) };
        // The taps go through one `sample_at` in a loop: it inlines whole (every interpolation
        // path), and a copy per tap (14 in all) made render-backend's release build 3.6× as
        // long. Each axis's coordinates at −1, 0 and +1 voxel are worked out once (9 for central
        // differences, 6 for the corners), as the unrolled taps shared them.
        let central = self.settings.gradient == Gradient::Central;
        let mut axes = [[Axis::zero(s); 3]; 3];
        for a in 0..3 {
            let h = s.splat(self.voxel[a]);
            axes[a][MINUS] = self.axis(s, s.sub(p[a], h), a);
            axes[a][PLUS] = self.axis(s, s.add(p[a], h), a);
            if central {
                axes[a][MID] = self.axis(s, p[a], a);
            }
        }
        let GradientTaps { picks, n } = &self.taps;
        let mut v = [s.splat(0.0); 8];
        let mut j = 0;
        while j < *n {
            let [px, py, pz] = picks[j];
            v[j] = self.sample_at(s, [axes[0][px], axes[1][py], axes[2][pz]], m);
            j += 1;
        }
        let mut g = [s.splat(0.0); 3];
        match self.settings.gradient {
            Gradient::Central => {
                for a in 0..3 {
                    g[a] = s.mul(s.sub(v[2 * a], v[2 * a + 1]), s.splat(0.5));
                }
            }
            Gradient::Smooth => {
                for (c, &vc) in v.iter().enumerate() {
                    for a in 0..3 {
                        g[a] = if picks[c][a] == PLUS { s.add(g[a], vc) } else { s.sub(g[a], vc) };
                    }
                }
                for ga in &mut g {
                    *ga = s.mul(*ga, s.splat(0.125));
                }
            }
        }
        let defined = s.ge(s.sqrt(dot3(s, g, g)), s.splat(2e-3));
        let mut q = g;
        for a in 0..3 {
            q[a] = s.div(g[a], s.splat(self.voxel[a]));
        }
        let inv = s.div(s.splat(1.0), s.sqrt(dot3(s, q, q)));
        let mut n = q;
        let mut l = d;
        for a in 0..3 {
            n[a] = neg(s, s.mul(q[a], inv));
            l[a] = neg(s, d[a]);
        }
        let ndl = dot3(s, n, l);
        if self.settings.deferred() {
            // Turned toward the eye, and zero where undefined.
            let facing = s.ge(ndl, s.splat(0.0));
            for a in 0..3 {
                n[a] = s.select(defined, s.select(facing, n[a], neg(s, n[a])), s.splat(0.0));
            }
            return (rgb, n);
        }
        let ndl = s.max(ndl, neg(s, ndl));
        let spec = s.mul(s.splat(sh.specular), powi(s, ndl, sh.shininess));
        let k = s.add(s.splat(sh.ambient), s.mul(s.splat(sh.diffuse), ndl));
        let mut out = rgb;
        for c in 0..3 {
            out[c] = s.select(defined, s.min(s.add(s.mul(rgb[c], k), spec), s.splat(1.0)), rgb[c]);
        }
        (out, n)
    }

    #[inline(always)]
    fn position<S: Simd>(&self, s: S, r: &Packet<S>, t: S::F) -> [S::F; 3] {
        [s.add(r.o[0], s.mul(r.d[0], t)), s.add(r.o[1], s.mul(r.d[1], t)), s.add(r.o[2], s.mul(r.d[2], t))]
    }

    /// For lanes `m` whose sample at `p` lies in a macro cell the transfer function makes
    /// transparent: the next sample index past the cell. Returns (skip mask, next k). The exit
    /// point is only worked out when some lane is in an empty cell.
    #[inline(always)]
    fn skip<S: Simd>(&self, s: S, r: &Packet<S>, p: [S::F; 3], t: S::F, k: S::F, m: S::M) -> (S::M, S::F) {
        let (empty, next, _) = self.cell(s, r, p, t, k, m, false);
        (empty, next)
    }

    /// [`Self::skip`], and where the ray leaves the cell of `p`, or its coarse cell where that is
    /// empty (worked out for every lane when `always`, else only when some lane is in an empty
    /// cell; +∞ where not).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn cell<S: Simd>(
        &self,
        s: S,
        r: &Packet<S>,
        p: [S::F; 3],
        t: S::F,
        k: S::F,
        m: S::M,
        always: bool,
    ) -> (S::M, S::F, S::F) {
        let inf = s.splat(f32::INFINITY);
        let Some(grid) = self.grid else { return (s.from_bits(0), k, inf) };
        let inv_cell = s.splat(1.0 / grid.cell as f32);
        let mut v = [s.splat(0.0); 3];
        let mut cf = v;
        for a in 0..3 {
            v[a] = self.voxel_coord(s, p[a], a);
            cf[a] = s.floor(s.mul(s.min(s.max(v[a], s.splat(0.0)), s.splat(self.dim_max[a])), inv_cell));
        }
        let flag = s.gather(&grid.empty, cell_index(s, cf, grid.cells), m);
        let empty = s.and(m, s.gt(flag, s.splat(0.5)));
        if !always && !s.any(empty) {
            return (empty, k, inf);
        }
        // The tree's coarse level, in the same flag: a lane in an empty coarse cell jumps past
        // all of it. The index is exact: cf holds integers, and the division is by a power of two.
        let coarse = s.and(empty, s.gt(flag, s.splat(1.5)));
        let cell = if self.coarse && s.any(coarse) {
            for a in 0..3 {
                cf[a] = s.select(coarse, s.floor(s.mul(cf[a], s.splat(1.0 / COARSE as f32))), cf[a]);
            }
            s.select(coarse, s.splat((grid.cell * COARSE) as f32), s.splat(grid.cell as f32))
        } else {
            s.splat(grid.cell as f32)
        };
        let mut t_exit = s.splat(f32::INFINITY);
        for a in 0..3 {
            // Where this axis leaves the cell, in ray parameter.
            let dv = s.mul(r.d[a], s.splat(self.vscale[a]));
            let pos = s.gt(dv, s.splat(0.0));
            let bound = s.mul(s.add(cf[a], s.select(pos, s.splat(1.0), s.splat(0.0))), cell);
            let moving = s.gt(s.max(dv, neg(s, dv)), s.splat(1e-12));
            let ta = s.add(t, s.div(s.sub(bound, v[a]), dv));
            t_exit = s.min(t_exit, s.select(moving, ta, s.splat(f32::INFINITY)));
        }
        // First k with t0 + (k + ½)·Δs ≥ t_exit, and always past the current one.
        let kk = s.sub(s.div(s.sub(t_exit, r.t0), s.splat(self.dt)), s.splat(0.5));
        let next = s.max(neg(s, s.floor(neg(s, kk))), s.add(k, s.splat(1.0)));
        (empty, next, t_exit)
    }

    /// Front-to-back compositing with early termination and the depth heuristic, and the layer
    /// cut where the scene has one. `scratch` is reused from packet to packet.
    #[inline(always)]
    pub fn trace<S: Simd>(&self, s: S, r: &Packet<S>, scratch: &mut Scratch) -> PacketResult<S> {
        match self.settings.compositing {
            Compositing::FrontToBack => self.front_to_back(s, r, scratch),
            Compositing::Mip => self.mip(s, r),
        }
    }

    /// Whether the heuristic's second pass reads the first pass's record instead of marching
    /// again: the two-pass heuristics on the plain march.
    fn records(&self) -> bool {
        self.lut.pairs.is_none()
            && matches!(self.settings.heuristic, DepthHeuristic::RelativeThreshold | DepthHeuristic::EntryExitMean)
    }

    /// The head of every march step: drops lanes past their exit, then gives this step's t and
    /// position, the lanes that skip an empty cell (and where to), and the lanes that sample.
    ///
    /// The grid is read only by lanes whose `check` (where they leave the cell they last
    /// looked up) has passed: neighbouring rays cross cell walls at nearly the same steps, so
    /// most steps of a packet read no grid at all. A sample that rounding puts just inside an
    /// empty cell before its lane looks again is sampled, and is transparent, as the skip
    /// would have made it: the cell's own voxels and margins classify to zero opacity.
    #[inline(always)]
    fn step<S: Simd>(&self, s: S, r: &Packet<S>, k: S::F, active: &mut S::M, check: &mut S::F) -> Option<Step<S>> {
        let t = self.t_of(s, r, k);
        *active = s.and(*active, s.lt(t, r.t1));
        if !s.any(*active) {
            return None;
        }
        let p = self.position(s, r, t);
        let due = s.and(*active, s.ge(t, *check));
        if self.grid.is_none() || !s.any(due) {
            return Some(Step { t, p, empty: s.from_bits(0), k_skip: k, m: *active });
        }
        let (empty, k_skip, t_exit) = self.cell(s, r, p, t, k, due, true);
        *check = s.select(due, t_exit, *check);
        Some(Step { t, p, empty, k_skip, m: s.andnot(*active, empty) })
    }

    #[inline(always)]
    fn t_of<S: Simd>(&self, s: S, r: &Packet<S>, k: S::F) -> S::F {
        s.add(r.t0, s.mul(s.add(k, s.splat(0.5)), s.splat(self.dt)))
    }

    #[inline(always)]
    fn front_to_back<S: Simd>(&self, s: S, r: &Packet<S>, scratch: &mut Scratch) -> PacketResult<S> {
        let Scratch { record, layers } = scratch;
        let mut sink = Composite::new(s, self.settings);
        // Not `Option::map`: a closure would be compiled without the path's target features.
        if let Some(cut) = self.cut {
            sink.layers = Some(Layering::new(s, cut, layers, r.o, r.d));
        }
        let (mut samples, steps, busy) = if self.lut.pairs.is_some() {
            (self.pieces(s, r, r.hit, &mut sink), 0, 0)
        } else {
            let at = self.samples(s, r, &mut sink, record);
            (at.samples, at.steps, at.busy)
        };
        let Composite { acc, nacc, tr, layers, .. } = sink;
        if let Some(l) = layers {
            l.finish(s);
        }
        PacketResult { steps, busy, ..self.finish(s, r, acc, nacc, tr, &mut samples, record, None) }
    }

    /// Whether this scene's packets may take new pixels as rays end ([`Stream`]): the plain
    /// march of one layer. A layer cut, pre-integration (whose second pass marches again),
    /// bricks and MIP keep whole packets. The two-pass heuristics' record is shared by the
    /// lanes, so each lane reads it from where its ray began.
    pub fn refills(&self) -> bool {
        self.settings.compositing == Compositing::FrontToBack
            && self.lut.pairs.is_none()
            && self.cut.is_none()
            && self.origin.is_none()
    }

    /// A stream whose lanes hold no ray yet.
    #[inline(always)]
    pub fn stream<S: Simd>(&self, s: S) -> Stream<S> {
        let (z, none) = (s.splat(0.0), s.from_bits(0));
        let sink = Composite::new(s, self.settings);
        Stream {
            r: Packet { o: [z; 3], d: [z; 3], t0: z, t1: z, hit: none },
            sink,
            at: March::start(s, none),
            start: z,
            recording: false,
        }
    }

    /// Before new rays start: the opacity record keeps only what the rays of lanes `held` read.
    #[inline(always)]
    pub fn compact<S: Simd>(&self, s: S, q: &mut Stream<S>, held: u32, scratch: &mut Scratch) {
        if !self.records() {
            return;
        }
        let start = s.to_array(q.start);
        let mut keep = scratch.record.steps.len();
        for (k, &from) in start.iter().enumerate().take(S::LANES) {
            if held & (1 << k) != 0 {
                keep = keep.min(from as usize);
            }
        }
        scratch.record.forget(keep);
        q.start = s.max(s.sub(q.start, s.splat(keep as f32)), s.splat(0.0));
    }

    /// Lanes `lanes` of `q` start the rays of `fresh`'s lanes there, from the march's start.
    #[inline(always)]
    pub fn load<S: Simd>(&self, s: S, q: &mut Stream<S>, fresh: &Packet<S>, lanes: S::M, scratch: &Scratch) {
        let z = s.splat(0.0);
        q.start = s.select(lanes, s.splat(scratch.record.steps.len() as f32), q.start);
        q.recording = self.records();
        for a in 0..3 {
            q.r.o[a] = s.select(lanes, fresh.o[a], q.r.o[a]);
            q.r.d[a] = s.select(lanes, fresh.d[a], q.r.d[a]);
            q.sink.nacc[a] = s.select(lanes, z, q.sink.nacc[a]);
        }
        q.r.t0 = s.select(lanes, fresh.t0, q.r.t0);
        q.r.t1 = s.select(lanes, fresh.t1, q.r.t1);
        let hit = s.and(lanes, fresh.hit);
        q.r.hit = s.or(s.andnot(q.r.hit, lanes), hit);
        for c in 0..4 {
            q.sink.acc[c] = s.select(lanes, z, q.sink.acc[c]);
        }
        q.sink.tr.reset(s, lanes);
        q.at.k = s.select(lanes, z, q.at.k);
        q.at.check = s.select(lanes, s.splat(f32::NEG_INFINITY), q.at.check);
        q.at.active = s.or(s.andnot(q.at.active, lanes), hit);
    }

    /// One step of `q`'s marching lanes; false when none marches.
    #[inline(always)]
    pub fn advance<S: Simd>(&self, s: S, q: &mut Stream<S>, scratch: &mut Scratch) -> bool {
        let mut rec = Recorder { record: &mut scratch.record, on: q.recording, done_at: self.record_done_at(s) };
        let more = self.sample_step(s, &q.r, &mut q.sink, &mut q.at, &mut rec);
        q.recording = rec.on;
        more
    }

    /// The lanes still marching.
    #[inline(always)]
    pub fn marching<S: Simd>(&self, s: S, q: &Stream<S>) -> u32 {
        s.bits(q.at.active)
    }

    /// The pixels of lanes `ended`, whose rays no longer march (the other lanes come out empty:
    /// a two-pass heuristic looks up only these in the record).
    #[inline(always)]
    pub fn result<S: Simd>(&self, s: S, q: &Stream<S>, ended: u32, scratch: &Scratch) -> PacketResult<S> {
        let r = Packet { hit: s.and(q.r.hit, s.from_bits(ended)), ..q.r };
        let mut samples = 0;
        self.finish(s, &r, q.sink.acc, q.sink.nacc, q.sink.tr, &mut samples, &scratch.record, Some(q.start))
    }

    /// A brick's part of each lane's ray ([`crate::sortlast::Partial`]), as
    /// [`crate::raycast::Reference::trace_partial`] computes it: the samples the brick owns,
    /// composited from the opacity `q.a_in`, each heuristic's state, and where `q.target` is
    /// reached. The march starts at `q.k0` (before the brick, so the gradient sees the sample
    /// in front of it) and `r.t1` is where it may stop (just past the brick). Stops at early
    /// termination. `record`: scratch for the opacities the part's own target
    /// ([`crate::sortlast::Partial::own`]) is looked up in.
    #[inline(always)]
    pub fn trace_partial<S: Simd>(
        &self,
        s: S,
        r: &Packet<S>,
        q: &PartialAsk<S>,
        record: &mut OpacityRecord,
    ) -> PartialLanes<S> {
        let st = self.settings;
        let h = st.heuristic;
        let needs_own = h.crosses();
        record.steps.clear();
        let (zero, one) = (s.splat(0.0), s.splat(1.0));
        let mut acc = [zero, zero, zero, q.a_in];
        let mut nacc = [zero; 3];
        let mut tr = Tracker::all(s);
        let et = s.splat(st.early_termination);
        let deferred = st.deferred();
        let (mut terminated, mut samples) = (s.from_bits(0), zero);
        let mut k = q.k0;
        let mut active = r.hit;
        let mut check = s.splat(f32::NEG_INFINITY);
        while let Some(Step { t, p, empty, k_skip, m }) = self.step(s, r, k, &mut active, &mut check) {
            if s.any(empty) {
                // A skipped cell is transparent: its first sample counts, in the brick or before.
                let own = s.and(empty, self.owns(s, p, &q.owned));
                tr.push(s, own, t, zero, acc[3], q.target);
                tr.before(s, s.andnot(empty, own), zero);
            }
            if s.any(m) {
                let own = s.and(m, self.owns(s, p, &q.owned));
                let v = self.sample(s, p, m);
                let [cr, cg, cb, a] = s.gather4(&self.lut.rgba, self.lut_index(s, v), m);
                tr.before(s, s.andnot(m, own), a);
                samples = s.add(samples, s.select(own, one, zero));
                let lit = s.and(own, s.gt(a, zero));
                if s.any(lit) {
                    self.over(s, p, r.d, [cr, cg, cb, a], lit, deferred, &mut acc, &mut nacc);
                    // Opacity changes only on lit lanes: these steps hold every rise
                    // ([`crate::sortlast::OwnSteps`] skips a lane's flat ones).
                    if needs_own {
                        record.steps.push([s.to_array(t), s.to_array(acc[3])]);
                    }
                }
                tr.push(s, own, t, a, acc[3], q.target);
                let stop = s.and(own, s.ge(acc[3], et));
                terminated = s.or(terminated, stop);
                active = s.andnot(active, stop);
            }
            k = s.select(empty, k_skip, s.add(k, one));
        }
        let own = if needs_own {
            let target = self.target(s, &tr, acc[3]);
            let (target, a_in, hit) = (s.to_array(target), s.to_array(q.a_in), s.bits(r.hit));
            let mut own = [None; MAX_LANES];
            for (k, slot) in own.iter_mut().enumerate().take(S::LANES) {
                if hit & (1 << k) != 0 {
                    let lane = record.steps.iter().map(|[t, acc]| (t[k], acc[k]));
                    *slot = crate::sortlast::OwnSteps::record(a_in[k], target[k], lane);
                }
            }
            own
        } else {
            [None; MAX_LANES]
        };
        PartialLanes { rgba: acc, normal: nacc, tr, terminated, samples, own }
    }

    /// Sample `rgba` (straight color, step-corrected opacity) at `p`, shaded and composited
    /// under `acc` on lanes `lit`; its normal weighted into `nacc` when `deferred`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn over<S: Simd>(
        &self,
        s: S,
        p: [S::F; 3],
        d: [S::F; 3],
        [cr, cg, cb, a]: [S::F; 4],
        lit: S::M,
        deferred: bool,
        acc: &mut [S::F; 4],
        nacc: &mut [S::F; 3],
    ) {
        let (rgb, n) = self.shade(s, p, d, [cr, cg, cb], lit);
        let w = s.mul(s.sub(s.splat(1.0), acc[3]), a);
        for c in 0..3 {
            acc[c] = s.select(lit, s.add(acc[c], s.mul(w, rgb[c])), acc[c]);
        }
        if deferred {
            for c in 0..3 {
                nacc[c] = s.select(lit, s.add(nacc[c], s.mul(w, n[c])), nacc[c]);
            }
        }
        acc[3] = s.select(lit, s.add(acc[3], w), acc[3]);
    }

    /// The plain march: every sample composited on its own.
    #[inline(always)]
    fn samples<S: Simd>(
        &self,
        s: S,
        r: &Packet<S>,
        sink: &mut Composite<'_, S>,
        record: &mut OpacityRecord,
    ) -> March<S> {
        record.steps.clear();
        let mut rec = Recorder { record, on: self.records(), done_at: self.record_done_at(s) };
        let mut at = March::start(s, r.hit);
        while self.sample_step(s, r, sink, &mut at, &mut rec) {}
        at
    }

    /// A relative threshold's target, rel · total, is at most rel (the total is at most 1): once
    /// every lane's opacity is past rel, its step is recorded.
    #[inline(always)]
    fn record_done_at<S: Simd>(&self, s: S) -> S::F {
        let st = self.settings;
        s.splat(if st.heuristic == DepthHeuristic::RelativeThreshold { st.relative_threshold } else { f32::INFINITY })
    }

    /// One step of the plain march on lanes `at.active`; false when none is left.
    #[inline(always)]
    fn sample_step<S: Simd>(
        &self,
        s: S,
        r: &Packet<S>,
        sink: &mut Composite<'_, S>,
        at: &mut March<S>,
        rec: &mut Recorder<'_, S>,
    ) -> bool {
        let (zero, one) = (s.splat(0.0), s.splat(1.0));
        let Some(Step { t, p, empty, k_skip, m }) = self.step(s, r, at.k, &mut at.active, &mut at.check) else {
            return false;
        };
        at.steps += 1;
        at.busy += s.bits(at.active).count_ones() as u64;
        let (et, thr) = (sink.et, sink.thr);
        let Composite { acc, nacc, tr, layers, .. } = sink;
        // A skipped cell is a run of zero-opacity samples: its first one still counts.
        tr.push(s, empty, t, zero, acc[3], thr);
        if s.any(m) {
            at.samples += s.bits(m).count_ones();
            let v = self.sample(s, p, m);
            let [cr, cg, cb, a] = s.gather4(&self.lut.rgba, self.lut_index(s, v), m);
            let lit = s.and(m, s.gt(a, zero));
            if s.any(lit) {
                let before = *acc;
                self.over(s, p, r.d, [cr, cg, cb, a], lit, self.settings.deferred(), acc, nacc);
                if let Some(l) = layers {
                    l.add(s, lit, t, &before, acc);
                }
                // Opacity changed only here, on lit lanes: the other steps need no record.
                if rec.on {
                    rec.record.steps.push([s.to_array(t), s.to_array(acc[3])]);
                    rec.on = s.any(s.andnot(at.active, s.ge(acc[3], rec.done_at)));
                }
            }
            tr.push(s, m, t, a, acc[3], thr);
            at.active = s.andnot(at.active, s.and(m, s.ge(acc[3], et)));
        }
        at.k = s.select(empty, k_skip, s.add(at.k, one));
        true
    }

    /// The pre-integrated march (module notes of [`crate::raycast`]): pieces between samples,
    /// handed to `sink` in order on lanes `lanes`. Returns the samples taken.
    #[inline(always)]
    fn pieces<S: Simd, K: PieceSink<S>>(&self, s: S, r: &Packet<S>, lanes: S::M, sink: &mut K) -> u32 {
        let Some(pairs) = &self.lut.pairs else { return 0 };
        let (zero, one, half) = (s.splat(0.0), s.splat(1.0), s.splat(0.5));
        let none = s.from_bits(0);
        let (mut k, mut active, mut samples) = (zero, lanes, 0u32);
        // s_{k−1} where known (not at k = 0, nor after a jump), and the last sample of lanes
        // whose ray still has a rest piece to come.
        let (mut prev_v, mut prev_ok) = (zero, none);
        let (mut last_t, mut last_v, mut rest) = (zero, zero, none);
        loop {
            let t = self.t_of(s, r, k);
            active = s.and(active, s.lt(t, r.t1));
            if !s.any(active) {
                break;
            }
            let m = active;
            let p = self.position(s, r, t);
            let (empty, k_skip) = self.skip(s, r, p, t, k, m);
            samples += s.bits(m).count_ones();
            let v = self.sample(s, p, m);
            let first = s.and(m, s.eq(k, zero));
            let t_prev = self.t_of(s, r, s.sub(k, one));
            let need = s.andnot(s.andnot(m, first), prev_ok);
            if s.any(need) {
                samples += s.bits(need).count_ones();
                prev_v = s.select(need, self.sample(s, self.position(s, r, t_prev), need), prev_v);
            }
            let at = self.pair_at(s, pairs, s.select(first, v, prev_v), v, m);
            // The half step before the first sample: 1 − √(1 − α), as `piece_alpha` computes it.
            let a = s.select(first, s.sub(one, s.sqrt(s.sub(one, at.a))), at.a);
            let tc = self.piece_at(s, pairs, &at, s.select(first, r.t0, t_prev), t, m);
            let stop = sink.piece(self, s, Piece { m, t: tc, at: &at, a, p: self.position(s, r, tc), d: r.d });
            let go = s.andnot(m, stop);
            active = s.andnot(active, stop);
            // A jump passes pieces inside one empty cell: transparent, but the first still counts.
            let jump = s.and(s.and(go, empty), s.gt(k_skip, s.add(k, one)));
            if s.any(jump) {
                let next = s.min(self.t_of(s, r, s.add(k, one)), r.t1);
                sink.skipped(s, jump, s.mul(s.add(t, next), half));
            }
            let step = s.andnot(go, jump);
            prev_v = s.select(step, v, prev_v);
            prev_ok = step;
            last_t = s.select(step, t, last_t);
            last_v = s.select(step, v, last_v);
            rest = s.or(s.andnot(rest, m), step);
            k = s.select(jump, k_skip, s.add(k, one));
        }
        if s.any(rest) {
            // The rest of the ray, a fraction of a step past the last sample, at its value.
            let at = self.pair_at(s, pairs, last_v, last_v, rest);
            let (a, ratio) = (s.to_array(at.a), s.to_array(s.div(s.sub(r.t1, last_t), s.splat(self.dt))));
            let mut out = [0f32; MAX_LANES];
            for (k, o) in out.iter_mut().enumerate().take(S::LANES) {
                *o = crate::tf::piece_alpha(a[k], ratio[k]);
            }
            let tc = self.piece_at(s, pairs, &at, last_t, r.t1, rest);
            let p = self.position(s, r, tc);
            sink.piece(self, s, Piece { m: rest, t: tc, at: &at, a: s.load(&out), p, d: r.d });
        }
        samples
    }

    /// Where between `front` and `back` a piece sits (its depth and where it is shaded), from
    /// the table's [`crate::tf::PairTable::at`], as [`crate::tf::PairTable::lookup_at`] reads it.
    #[inline(always)]
    fn piece_at<S: Simd>(&self, s: S, pairs: &PairSoa, at: &Bilerp<S>, front: S::F, back: S::F, m: S::M) -> S::F {
        let zero = s.splat(0.0);
        let seen = s.and(m, s.gt(at.a, zero));
        let w = if s.any(seen) {
            let w = s.min(s.max(s.div(at.read(s, &pairs.at, seen), at.a), zero), s.splat(1.0));
            s.select(seen, w, s.splat(0.5))
        } else {
            s.splat(0.5)
        };
        s.add(front, s.mul(s.sub(back, front), w))
    }

    /// Where a bilinear pair-table lookup reads, and its opacity, as [`crate::tf::PairTable::lookup`].
    #[inline(always)]
    fn pair_at<S: Simd>(&self, s: S, pairs: &PairSoa, front: S::F, back: S::F, m: S::M) -> Bilerp<S> {
        let n = pairs.size as i32;
        let (i, fx) = self.bin(s, n, front);
        let (j, fy) = self.bin(s, n, back);
        let i00 = s.iadd(s.imul(i, s.splat_i(n)), j);
        let mut b = Bilerp { i00, n, fx, fy, a: s.splat(0.0) };
        b.a = b.read(s, &pairs.a, m);
        b
    }

    #[inline(always)]
    fn bin<S: Simd>(&self, s: S, n: i32, v: S::F) -> (S::I, S::F) {
        let top = s.splat((n - 1) as f32);
        let x = s.min(s.max(s.mul(v, top), s.splat(0.0)), top);
        let i = s.imin(s.to_i(s.floor(x)), s.splat_i(n - 2));
        (i, s.sub(x, s.to_f(i)))
    }

    /// The nearest of `n` table entries, clamped, as [`Lut::index`] rounds.
    #[inline(always)]
    fn entry<S: Simd>(&self, s: S, n: i32, v: S::F) -> S::I {
        let i = s.to_i(s.add(s.mul(v, s.splat((n - 1) as f32)), s.splat(0.5)));
        s.imin(s.imax(i, s.splat_i(0)), s.splat_i(n - 1))
    }

    /// The depth point from the first pass's state, with the second pass (or its record) where
    /// the heuristic needs one.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn finish<S: Simd>(
        &self,
        s: S,
        r: &Packet<S>,
        acc: [S::F; 4],
        nacc: [S::F; 3],
        tr: Tracker<S>,
        samples: &mut u32,
        record: &OpacityRecord,
        from: Option<S::F>,
    ) -> PacketResult<S> {
        let st = self.settings;
        let zero = s.splat(0.0);
        let has = s.and(r.hit, s.ge(acc[3], s.splat(HOLE_ALPHA)));
        let h = st.heuristic;
        let (depth_t, found) = match h {
            DepthHeuristic::Entry => (tr.entry_t, tr.has_entry),
            DepthHeuristic::Exit => (tr.exit_t, tr.has_entry),
            DepthHeuristic::Midpoint => (s.mul(s.add(tr.entry_t, tr.exit_t), s.splat(0.5)), tr.has_entry),
            DepthHeuristic::Peak => (tr.peak_t, tr.has_entry),
            DepthHeuristic::Threshold => {
                (s.select(tr.crossed, tr.crossed_t, tr.exit_t), s.or(tr.crossed, tr.has_entry))
            }
            DepthHeuristic::Gradient => (tr.grad_t, tr.has_grad),
            DepthHeuristic::RelativeThreshold | DepthHeuristic::EntryExitMean => {
                let target = self.target(s, &tr, acc[3]);
                let (t2, f2, n2) = if self.lut.pairs.is_some() {
                    let mut sink = Reach { a_acc: zero, target, found_t: zero, found: s.from_bits(0) };
                    let n = self.pieces(s, r, has, &mut sink);
                    (sink.found_t, sink.found, n)
                } else {
                    record.reach(s, target, has, from)
                };
                *samples += n2;
                (s.select(f2, t2, tr.exit_t), s.or(f2, tr.has_entry))
            }
        };
        PacketResult {
            rgba: acc,
            depth_t,
            has_depth: s.and(has, found),
            samples: *samples,
            normal: nacc,
            steps: 0,
            busy: 0,
        }
    }

    /// A threshold heuristic's target opacity, lane-wise, in the float operations of
    /// [`crate::raycast::heuristics::target_opacity`]: the level, r · `total`, or the mean of
    /// the entry's opacity and `total`. Keep in sync.
    #[inline(always)]
    fn target<S: Simd>(&self, s: S, tr: &Tracker<S>, total: S::F) -> S::F {
        let st = self.settings;
        match st.heuristic {
            DepthHeuristic::RelativeThreshold => s.mul(s.splat(st.relative_threshold), total),
            DepthHeuristic::EntryExitMean => {
                s.mul(s.add(s.select(tr.has_entry, tr.entry_acc, s.splat(0.0)), total), s.splat(0.5))
            }
            _ => s.splat(st.threshold),
        }
    }

    /// Maximum intensity projection (no empty-space skipping: the maximum may sit in a cell the
    /// transfer function hides).
    #[inline(always)]
    fn mip<S: Simd>(&self, s: S, r: &Packet<S>) -> PacketResult<S> {
        let mut best = s.splat(f32::NEG_INFINITY);
        let (mut best_t, mut k) = (r.t0, s.splat(0.0));
        let mut active = r.hit;
        let mut any_sample = s.from_bits(0);
        let mut samples = 0;
        loop {
            let t = self.t_of(s, r, k);
            active = s.and(active, s.lt(t, r.t1));
            if !s.any(active) {
                break;
            }
            samples += s.bits(active).count_ones();
            any_sample = s.or(any_sample, active);
            let v = self.sample(s, self.position(s, r, t), active);
            let better = s.and(active, s.gt(v, best));
            best = s.select(better, v, best);
            best_t = s.select(better, t, best_t);
            k = s.add(k, s.splat(1.0));
        }
        let li = self.lut_index(s, best);
        let m = any_sample;
        let a = s.gather(&self.lut.a_raw, li, m);
        let rgba = [
            s.mul(s.gather(&self.lut.r, li, m), a),
            s.mul(s.gather(&self.lut.g, li, m), a),
            s.mul(s.gather(&self.lut.b, li, m), a),
            a,
        ];
        let normal = [s.splat(0.0); 3];
        PacketResult {
            rgba,
            depth_t: best_t,
            has_depth: s.and(m, s.ge(a, s.splat(HOLE_ALPHA))),
            samples,
            normal,
            steps: 0,
            busy: 0,
        }
    }
}

/// The flat index of cells `c` (integer floats) in a grid of `cells` per axis.
#[inline(always)]
fn cell_index<S: Simd>(s: S, c: [S::F; 3], cells: [usize; 3]) -> S::I {
    s.iadd(
        s.to_i(c[0]),
        s.iadd(
            s.imul(s.to_i(c[1]), s.splat_i(cells[0] as i32)),
            s.imul(s.to_i(c[2]), s.splat_i((cells[0] * cells[1]) as i32)),
        ),
    )
}
