//! The scalar reference ray caster: one ray at a time, written for clarity. It is the oracle
//! every faster backend is tested against.

use super::heuristics::target_opacity;
use super::layers::{Cut, MIN_APART_VOXELS};
use super::{
    intersect_box, render_rays, Compositing, DepthTracker, Interp, RayResult, RenderOutput, RenderSettings, HOLE_ALPHA,
};
use crate::tf::{piece_alpha, Lut};
use crate::volume::Volume;
use glam::{DVec3, Vec3};
use reprojection::Camera;
use std::ops::ControlFlow;

pub struct Reference<'a> {
    cut: super::layers::Cut<'a>,
    /// The volume's geometry: its box, voxel transform and step (the whole volume's, also
    /// when rendering a brick).
    vol: &'a Volume,
    /// What samples read: `vol`, or a brick of it (see [`Self::brick`]).
    data: &'a Volume,
    /// A brick's held box starts at this voxel of the whole volume.
    origin: [f32; 3],
    /// A brick renders only the samples in its owned box: [lo − ½, hi − ½) per axis in the whole
    /// volume's continuous voxel coordinates.
    owned: Option<[[f32; 2]; 3]>,
    /// The same box in object space, where rays are cut to it.
    owned_box: Option<(DVec3, DVec3)>,
    lut: &'a Lut,
    s: &'a RenderSettings,
    dt: f32,
    /// One voxel along each axis, in object units (for gradients).
    voxel: Vec3,
    to_voxel: ([f32; 3], [f32; 3]),
}

impl<'a> Reference<'a> {
    pub fn new(vol: &'a Volume, lut: &'a Lut, s: &'a RenderSettings) -> Self {
        let e = vol.extent();
        let voxel = Vec3::new(
            (e.x / vol.dims[0] as f64) as f32,
            (e.y / vol.dims[1] as f64) as f32,
            (e.z / vol.dims[2] as f64) as f32,
        );
        let cut = super::layers::Cut::PerRay;
        let (data, origin, owned, owned_box) = (vol, [0.0; 3], None, None);
        let to_voxel = vol.voxel_transform();
        Self { cut, vol, data, origin, owned, owned_box, lut, s, dt: s.step(vol), voxel, to_voxel }
    }

    /// Renders brick `owned` of `geometry` for sort-last compositing ([`crate::sortlast`]):
    /// `data` holds the voxels of `held` (the owned box and its ghost layer), with the whole
    /// volume's value range. Samples stay on the whole volume's grid, so the bricks' samples
    /// are exactly the whole ray's.
    pub fn brick(
        geometry: &'a Volume,
        data: &'a Volume,
        owned: &crate::bricks::Region,
        held: &crate::bricks::Region,
        lut: &'a Lut,
        s: &'a RenderSettings,
    ) -> Self {
        let origin = std::array::from_fn(|a| held[a].start as f32);
        let owned: [[f32; 2]; 3] = std::array::from_fn(|a| [owned[a].start as f32 - 0.5, owned[a].end as f32 - 0.5]);
        let (scale, offset) = geometry.voxel_transform();
        let to_object = |k: usize| {
            DVec3::from_array(std::array::from_fn(|a| (owned[a][k] as f64 - offset[a] as f64) / scale[a] as f64))
        };
        let owned_box = Some((to_object(0), to_object(1)));
        Self { data, origin, owned: Some(owned), owned_box, ..Self::new(geometry, lut, s) }
    }

    /// Cuts layered frames' rays this way (per ray by default).
    pub fn with_cut(self, cut: super::layers::Cut<'a>) -> Self {
        Self { cut, ..self }
    }

    pub fn render(&self, camera: &Camera) -> RenderOutput {
        let deferred = self.s.shading.filter(|_| self.s.deferred());
        render_rays(self.vol, camera, self.s.depth_precision, deferred, self.s.layers.max(), |o, d| self.trace(o, d))
    }

    fn sample(&self, p: Vec3) -> f32 {
        let g = self.vol.to_voxel(p.to_array(), &self.to_voxel);
        let v = std::array::from_fn(|a| g[a] - self.origin[a]);
        match self.s.interp {
            Interp::Nearest => self.data.sample_nearest(v),
            Interp::Trilinear => self.data.sample_trilinear(v),
        }
    }

    /// Whether a brick owns the sample at `p` (always without a brick).
    fn owns(&self, p: Vec3) -> bool {
        let Some(b) = &self.owned else { return true };
        let g = self.vol.to_voxel(p.to_array(), &self.to_voxel);
        (0..3).all(|a| g[a] >= b[a][0] && g[a] < b[a][1])
    }

    /// The unit normal (minus the gradient, from central differences) turned toward the eye,
    /// where the gradient is defined.
    fn normal(&self, p: Vec3, dir: Vec3) -> Option<Vec3> {
        let mut g = Vec3::ZERO;
        match self.s.gradient {
            super::Gradient::Central => {
                for a in 0..3 {
                    let mut e = Vec3::ZERO;
                    e[a] = self.voxel[a];
                    g[a] = (self.sample(p + e) - self.sample(p - e)) * 0.5;
                }
            }
            super::Gradient::Smooth => {
                // Four differences 2 voxels apart per axis, summed in corner order (as the
                // SIMD and GPU paths sum them).
                for c in 0..8 {
                    let sg = Vec3::from(super::Gradient::corner(c));
                    g += sg * self.sample(p + sg * self.voxel);
                }
                g *= 0.125;
            }
        }
        if g.length() < 2e-3 {
            return None;
        }
        let n = -(g / self.voxel).normalize();
        Some(if n.dot(dir) > 0.0 { -n } else { n })
    }

    /// Blinn–Phong with a headlight (so H = L), two-sided, only where the gradient is defined.
    fn shade(&self, n: Option<Vec3>, dir: Vec3, rgb: [f32; 3]) -> [f32; 3] {
        let (Some(sh), Some(n)) = (self.s.shading, n) else { return rgb };
        let (k, spec) = sh.terms(n.dot(-dir).abs());
        rgb.map(|c| (c * k + spec).min(1.0))
    }

    /// Visits the samples of a ray in order with (t, position); stops when `f` breaks.
    fn march(&self, o: Vec3, d: Vec3, t0: f32, t1: f32, f: impl FnMut(f32, Vec3) -> ControlFlow<()>) -> u32 {
        self.march_from(o, d, t0, t1, 0, f)
    }

    /// As [`Self::march`], from sample `k0` of the ray's grid; returns the index after the last.
    fn march_from(
        &self,
        o: Vec3,
        d: Vec3,
        t0: f32,
        t1: f32,
        k0: u32,
        mut f: impl FnMut(f32, Vec3) -> ControlFlow<()>,
    ) -> u32 {
        let mut k = k0;
        loop {
            let t = t0 + (k as f32 + 0.5) * self.dt;
            if t >= t1 {
                return k;
            }
            k += 1;
            if f(t, o + d * t).is_break() {
                return k;
            }
        }
    }

    pub fn trace(&self, o: DVec3, d: DVec3) -> RayResult {
        let Some((t0, t1)) = intersect_box(o, d, self.vol.box_min(), self.vol.box_max()) else {
            return RayResult::MISS;
        };
        let (o, d, t0, t1) = (o.as_vec3(), d.as_vec3(), t0 as f32, t1 as f32);
        match self.s.compositing {
            Compositing::Mip => self.trace_mip(o, d, t0, t1),
            Compositing::FrontToBack => self.trace_front_to_back(o, d, t0, t1),
        }
    }

    /// Visits what a ray composites, in order, as (t, straight RGB and opacity, the position it is
    /// shaded at): its samples, or with a pair table its pieces (module notes of
    /// [`crate::raycast`]). Stops when `f` breaks; returns the samples taken.
    fn composite_march(
        &self,
        o: Vec3,
        d: Vec3,
        t0: f32,
        t1: f32,
        mut f: impl FnMut(f32, [f32; 4], Vec3) -> ControlFlow<()>,
    ) -> u32 {
        let Some(pairs) = &self.lut.pairs else {
            return self.march(o, d, t0, t1, |t, p| f(t, self.lut.lookup(self.sample(p)), p));
        };
        let mut prev: Option<(f32, f32)> = None;
        let mut stopped = false;
        // A piece sits (its depth, and where it is shaded) where its colour comes from
        // (`PairTable::at`), not at a sample: so an isosurface is lit where the value crosses it.
        let piece = |front: f32, back: f32, vf: f32, vb: f32| {
            let (c, at) = pairs.segment(vf, vb);
            let t = front + (back - front) * at;
            (c, (t, o + d * t))
        };
        let n = self.march(o, d, t0, t1, |t, p| {
            let v = self.sample(p);
            let (c, (tc, pc)) = match prev {
                None => {
                    let (mut c, at) = piece(t0, t, v, v);
                    c[3] = piece_alpha(c[3], 0.5);
                    (c, at)
                }
                Some((tp, vp)) => piece(tp, t, vp, v),
            };
            prev = Some((t, v));
            let flow = f(tc, c, pc);
            stopped = flow.is_break();
            flow
        });
        if let (false, Some((tp, vp))) = (stopped, prev) {
            let (mut c, (tc, pc)) = piece(tp, t1, vp, vp);
            c[3] = piece_alpha(c[3], (t1 - tp) / self.dt);
            let _ = f(tc, c, pc);
        }
        n
    }

    /// A sample's (or piece's) color, lit unless deferred, and (when shading) its normal at `p`.
    fn classify(&self, [r, g, b, a]: [f32; 4], p: Vec3, d: Vec3) -> ([f32; 4], Option<Vec3>) {
        if a <= 0.0 || self.s.shading.is_none() {
            return ([r, g, b, a], None);
        }
        let n = self.normal(p, d);
        if self.s.deferred() {
            return ([r, g, b, a], n);
        }
        let [r, g, b] = self.shade(n, d, [r, g, b]);
        ([r, g, b, a], n)
    }

    fn trace_front_to_back(&self, o: Vec3, d: Vec3, t0: f32, t1: f32) -> RayResult {
        let s = self.s;
        let mut acc = [0f32; 4];
        let mut normal = Vec3::ZERO;
        let mut tracker = DepthTracker::new(s.threshold);
        let layered = s.layers.max() > 1;
        let mut segmenter = super::layers::Segmenter::default();
        let mut samples = self.composite_march(o, d, t0, t1, |t, c, p| {
            let (c, n) = self.classify(c, p, d);
            let a = c[3];
            let w = (1.0 - acc[3]) * a;
            if layered {
                segmenter.push(t, [c[0], c[1], c[2]], w);
            }
            for k in 0..3 {
                acc[k] += w * c[k];
            }
            normal += w * n.unwrap_or(Vec3::ZERO);
            acc[3] += w;
            tracker.push(t, a, acc[3]);
            if acc[3] >= s.early_termination {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
        let depth_t = if acc[3] < HOLE_ALPHA {
            None
        } else if s.heuristic.is_two_pass() {
            let entry = tracker.entry().map(|e| e.1);
            // Some for both two-pass heuristics.
            let target =
                target_opacity(s.heuristic, s.threshold, s.relative_threshold, entry, acc[3]).unwrap_or(acc[3]);
            let (mut a_acc, mut found) = (0f32, None);
            samples += self.composite_march(o, d, t0, t1, |t, c, _| {
                let a = c[3];
                a_acc += (1.0 - a_acc) * a;
                if a_acc >= target {
                    found = Some(t);
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            });
            found.or(tracker.one_pass(reprojection::DepthHeuristic::Exit))
        } else {
            tracker.one_pass(s.heuristic)
        };
        let normal = if s.deferred() { normal.to_array() } else { [0.0; 3] };
        let segments = if !layered {
            Default::default()
        } else {
            let at = |t: f32| (o + d * t).to_array();
            match &self.cut {
                Cut::PerRay => segmenter.finish(s.layers.max(), MIN_APART_VOXELS * self.vol.unit_step() as f32),
                Cut::Slabs(axis, slabs) => segmenter.finish_slabs(slabs, |t| axis.depth(at(t))),
                Cut::Histogram(axis, lo, hi, hist) => {
                    if let Ok(mut h) = hist.lock() {
                        segmenter.add_to(&mut h, *lo, *hi, |t| axis.depth(at(t)));
                    }
                    Default::default()
                }
            }
        };
        RayResult { rgba: acc, hit: true, depth_t, samples, normal, segments }
    }

    /// One ray's part in this brick ([`Self::brick`]), composited on from accumulated opacity
    /// `a_in` (what the bricks in front gathered), stopped where the accumulated opacity
    /// reaches early termination, as the whole ray is; `target`: note where it first reaches
    /// that opacity. Front to back, sampled (not pre-integrated), one layer.
    pub fn trace_partial(&self, o: DVec3, d: DVec3, a_in: f32, target: Option<f32>) -> crate::sortlast::Partial {
        use crate::sortlast::Partial;
        let Some((t0, t1)) = intersect_box(o, d, self.vol.box_min(), self.vol.box_max()) else {
            return Partial::default();
        };
        // Only the samples near the brick are visited: from one before the first whose t lies
        // in the brick's box (its float grid is the whole ray's, so `owns` decides exactly).
        let k0 = match self.owned_box.map(|(lo, hi)| intersect_box(o, d, lo, hi)) {
            None => 0,
            Some(None) => return Partial { hit: true, ..Default::default() },
            Some(Some((b0, _))) => (((b0 - t0) / self.dt as f64 - 0.5).floor() - 1.0).max(0.0) as u32,
        };
        let (o, d, t0, t1) = (o.as_vec3(), d.as_vec3(), t0 as f32, t1 as f32);
        let s = self.s;
        let mut acc = [0f32, 0.0, 0.0, a_in];
        let mut normal = Vec3::ZERO;
        let mut tracker: Option<DepthTracker> = None;
        let (mut k, mut samples, mut crossed, mut terminated) = (k0, 0u32, None, false);
        // (t, opacity after) of every owned sample, where a threshold heuristic needs the
        // crossing of the part's own target ([`Partial::own`]).
        let needs_own = s.heuristic.crosses();
        let mut record: Vec<(f32, f32)> = Vec::new();
        self.march_from(o, d, t0, t1, k0, |t, p| {
            k += 1;
            if !self.owns(p) {
                // The brick is convex: once left, never entered again.
                return if tracker.is_some() { ControlFlow::Break(()) } else { ControlFlow::Continue(()) };
            }
            let tr = tracker.get_or_insert_with(|| {
                // The sample before (one step back, inside the ghost layer) on the whole ray's
                // grid, computed as `march` computes it.
                let prev = (k >= 2).then(|| t0 + ((k - 2) as f32 + 0.5) * self.dt);
                let prev_alpha = prev.map_or(0.0, |tp| self.lut.lookup(self.sample(o + d * tp))[3]);
                DepthTracker::after(s.threshold, prev_alpha)
            });
            samples += 1;
            let (c, n) = self.classify(self.lut.lookup(self.sample(p)), p, d);
            let a = c[3];
            let w = (1.0 - acc[3]) * a;
            for i in 0..3 {
                acc[i] += w * c[i];
            }
            normal += w * n.unwrap_or(Vec3::ZERO);
            acc[3] += w;
            tr.push(t, a, acc[3]);
            if needs_own {
                record.push((t, acc[3]));
            }
            if crossed.is_none() && target.is_some_and(|g| acc[3] >= g) {
                crossed = Some(t);
            }
            if acc[3] >= s.early_termination {
                terminated = true;
                return ControlFlow::Break(());
            }
            ControlFlow::Continue(())
        });
        let tr = tracker.unwrap_or_else(|| DepthTracker::new(s.threshold));
        // Not reached where it was reached before the part began: the ask it answers comes
        // only from below the target.
        let own = target_opacity(s.heuristic, s.threshold, s.relative_threshold, tr.entry().map(|e| e.1), acc[3])
            .and_then(|g| crate::sortlast::OwnSteps::record(a_in, g, record));
        Partial {
            hit: true,
            rgba: acc,
            normal: normal.to_array(),
            entry: tr.entry(),
            exit: tr.exit(),
            peak: tr.peak(),
            gradient: tr.gradient(),
            crossed,
            terminated,
            samples,
            own,
        }
    }

    fn trace_mip(&self, o: Vec3, d: Vec3, t0: f32, t1: f32) -> RayResult {
        let (mut best, mut best_t) = (f32::NEG_INFINITY, t0);
        let samples = self.march(o, d, t0, t1, |t, p| {
            let v = self.sample(p);
            if v > best {
                best = v;
                best_t = t;
            }
            ControlFlow::Continue(())
        });
        if samples == 0 {
            return RayResult { hit: true, samples, ..RayResult::MISS };
        }
        let i = self.lut.index(best);
        let a = self.lut.alpha_raw[i];
        let [r, g, b, _] = self.lut.rgba[i];
        let rgba = [r * a, g * a, b * a, a];
        RayResult { rgba, hit: true, depth_t: (a >= HOLE_ALPHA).then_some(best_t), samples, ..RayResult::MISS }
    }
}
