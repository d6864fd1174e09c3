//! Multi-layer frames on the SIMD path: each lane's contributions cut at the frame's slabs of
//! eye depth, as [`crate::raycast::layers::Segmenter::finish_slabs`] cuts a reference ray.
//!
//! Eye depth grows along every ray of a view (a ray leaves the eye), so a lane's slab index
//! only grows: a lane keeps one open segment in vector registers and hands it to
//! [`LayerScratch`] when a contribution lands in a later slab, at most once per slab. The
//! probe that places the slabs adds each contribution's opacity to a histogram instead.

use super::simd::{Simd, MAX_LANES};
use reprojection::MAX_LAYERS;

/// How a frame's rays are cut.
#[derive(Clone, Copy, Debug)]
pub(crate) enum LaneCut<'a> {
    /// Every ray at these eye depths (ascending, at most `MAX_LAYERS − 1`).
    Slabs { axis: [f32; 4], bounds: &'a [f32] },
    /// The probe: each contribution's opacity into bins of eye depth over `[lo, hi)`.
    Histogram { axis: [f32; 4], lo: f32, hi: f32 },
}

impl LaneCut<'_> {
    fn axis(&self) -> [f32; 4] {
        match *self {
            LaneCut::Slabs { axis, .. } | LaneCut::Histogram { axis, .. } => axis,
        }
    }
}

/// A packet's segments, lanes as traced, and the probe's histogram: per worker, reused.
pub(crate) struct LayerScratch {
    /// Per slab: premultiplied RGBA of the segment on its own, then its front and back t.
    pub seg: [[[f32; MAX_LANES]; 6]; MAX_LAYERS],
    /// Per slab: the lanes that have a segment there.
    pub has: [u32; MAX_LAYERS],
    pub hist: Vec<f64>,
}

impl Default for LayerScratch {
    fn default() -> Self {
        Self { seg: [[[0.0; MAX_LANES]; 6]; MAX_LAYERS], has: [0; MAX_LAYERS], hist: Vec::new() }
    }
}

/// One packet's open segments.
pub(crate) struct Layering<'x, S: Simd> {
    cut: LaneCut<'x>,
    out: &'x mut LayerScratch,
    /// Eye depth along each ray: e0 + ed · t.
    e0: S::F,
    ed: S::F,
    open: S::M,
    /// The open segment's sums of w · rgb and w.
    sum: [S::F; 4],
    back: S::F,
    /// Where the open segment's slab ends (eye depth; +∞ for the last slab).
    next: S::F,
    /// What changes only where a segment opens, kept out of registers: its slab, its front t
    /// and the ray's opacity in front of it.
    cur: [f32; MAX_LANES],
    front: [f32; MAX_LANES],
    before: [f32; MAX_LANES],
}

impl<'x, S: Simd> Layering<'x, S> {
    #[inline(always)]
    pub fn new(s: S, cut: LaneCut<'x>, out: &'x mut LayerScratch, o: [S::F; 3], d: [S::F; 3]) -> Self {
        let a = cut.axis();
        let row = [s.splat(a[0]), s.splat(a[1]), s.splat(a[2])];
        let e0 = s.add(super::kernel::dot3(s, o, row), s.splat(a[3]));
        let ed = super::kernel::dot3(s, d, row);
        out.has = [0; MAX_LAYERS];
        let zero = s.splat(0.0);
        Self {
            cut,
            out,
            e0,
            ed,
            open: s.from_bits(0),
            sum: [zero; 4],
            back: zero,
            next: zero,
            cur: [0.0; MAX_LANES],
            front: [0.0; MAX_LANES],
            before: [0.0; MAX_LANES],
        }
    }

    /// Lanes `m` composited a sample (or piece) at `t`: the ray's accumulation went from
    /// `before` to `after`, so it added `after − before` (w · rgb and w, as the reference
    /// pushes them; lanes whose opacity did not grow added nothing).
    #[inline(always)]
    pub fn add(&mut self, s: S, m: S::M, t: S::F, before: &[S::F; 4], after: &[S::F; 4]) {
        let zero = s.splat(0.0);
        let w = s.sub(after[3], before[3]);
        let c = s.and(m, s.gt(w, zero));
        if !s.any(c) {
            return;
        }
        let e = s.add(self.e0, s.mul(self.ed, t));
        let bounds = match self.cut {
            LaneCut::Histogram { lo, hi, .. } => {
                let (e, w, bits) = (s.to_array(e), s.to_array(w), s.bits(c));
                let n = self.out.hist.len();
                for k in (0..S::LANES).filter(|k| bits & (1 << k) != 0) {
                    let b = ((e[k] - lo) / (hi - lo) * n as f32).floor();
                    self.out.hist[(b.max(0.0) as usize).min(n - 1)] += w[k] as f64;
                }
                return;
            }
            LaneCut::Slabs { bounds, .. } => bounds,
        };
        // Most contributions land in the open segment: one compare with its slab's end. The
        // slab index only grows along a ray, so past that end lies a later slab.
        let crossing = s.and(s.and(c, self.open), s.ge(e, self.next));
        let opening = s.andnot(c, self.open);
        if s.any(s.or(crossing, opening)) {
            if s.any(crossing) {
                self.flush(s, crossing);
            }
            self.open_at(s, s.or(crossing, opening), e, t, before[3], bounds);
        }
        for k in 0..4 {
            self.sum[k] = s.select(c, s.add(self.sum[k], s.sub(after[k], before[k])), self.sum[k]);
        }
        self.back = s.select(c, t, self.back);
        self.open = s.or(self.open, c);
    }

    /// Opens segments on lanes `m`, in the slab of eye depth `e`, empty.
    #[inline(always)]
    fn open_at(&mut self, s: S, m: S::M, e: S::F, t: S::F, before: S::F, bounds: &[f32]) {
        let (zero, one) = (s.splat(0.0), s.splat(1.0));
        let (mut idx, mut next) = (zero, s.splat(f32::INFINITY));
        // Bounds ascend: the slab's end is the first bound past e.
        for &b in bounds.iter().rev() {
            let past = s.ge(e, s.splat(b));
            idx = s.add(idx, s.select(past, one, zero));
            next = s.select(past, next, s.splat(b));
        }
        for k in 0..4 {
            self.sum[k] = s.select(m, zero, self.sum[k]);
        }
        self.next = s.select(m, next, self.next);
        let bits = s.bits(m);
        let (idx, t, before) = (s.to_array(idx), s.to_array(t), s.to_array(before));
        for k in (0..S::LANES).filter(|k| bits & (1 << k) != 0) {
            (self.cur[k], self.front[k], self.before[k]) = (idx[k], t[k], before[k]);
        }
    }

    /// Hands lanes `m`'s open segments to the scratch, each over the transmittance in front of
    /// it (`layers::local`), and closes them.
    #[inline(always)]
    fn flush(&mut self, s: S, m: S::M) {
        // No closures here: one would be compiled without the path's target features.
        let sum = [s.to_array(self.sum[0]), s.to_array(self.sum[1]), s.to_array(self.sum[2]), s.to_array(self.sum[3])];
        let back = s.to_array(self.back);
        let bits = s.bits(m);
        for k in (0..S::LANES).filter(|k| bits & (1 << k) != 0) {
            let j = self.cur[k] as usize;
            let tr = (1.0 - self.before[k]).max(1e-6);
            let seg = &mut self.out.seg[j];
            for c in 0..4 {
                seg[c][k] = (sum[c][k] / tr).min(1.0);
            }
            (seg[4][k], seg[5][k]) = (self.front[k], back[k]);
            self.out.has[j] |= 1 << k;
        }
        self.open = s.andnot(self.open, m);
    }

    /// Hands every open segment on: the ray has ended.
    #[inline(always)]
    pub fn finish(mut self, s: S) {
        let open = self.open;
        if s.any(open) {
            self.flush(s, open);
        }
    }
}
