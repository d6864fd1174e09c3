//! The SIMD ray caster over one brick of a k-d tree ([`crate::sortlast`]): the parts of the
//! whole volume's rays that fall in the brick, in packets, as
//! [`crate::raycast::Reference::brick`] computes them one ray at a time.
//!
//! Rays, steps and the depth grid are the whole volume's, and a sample's voxel coordinate is
//! the whole volume's minus the brick's origin (exact: the origin is an integer), so a brick
//! samples exactly where the single-node cpu render does, and two bricks agree on which one
//! owns a sample. Empty-space skipping reads a macro grid over the brick's own voxels.

use super::kernel::{LutSoa, OpacityRecord, PartialAsk, Scene};
use super::simd::{self, Simd, SimdPath, WithSimd, MAX_LANES};
use super::{ndc, rays, slab};
use crate::bricks::Brick;
use crate::grid::MacroGrid;
use crate::raycast::{FrameSetup, RenderSettings};
use crate::sortlast::{Ask, BrickCaster, Partial};
use crate::tf::Lut;
use crate::volume::Volume;
use reprojection::Camera;

/// One brick, ready to trace.
pub struct CpuBrick<'a> {
    geometry: &'a Volume,
    data: &'a Volume,
    origin: [f32; 3],
    /// The owned box in the data's voxel coordinates, half open, as the reference bounds it.
    owned: [[f32; 2]; 3],
    /// The owned box in object space, where the march starts and stops.
    owned_box: ([f32; 3], [f32; 3]),
    lut: LutSoa,
    grid: Option<MacroGrid>,
    settings: &'a RenderSettings,
    simd: SimdPath,
}

impl<'a> CpuBrick<'a> {
    /// `brick` of `geometry`, whose voxels `data` holds over its held box (the owned box and
    /// its ghost layer) with the whole volume's value range. `grid`: a min/max grid of `data`
    /// (built once per volume), whose empty flags for `lut` are made here; none turns
    /// skipping off.
    pub fn new(
        geometry: &'a Volume,
        data: &'a Volume,
        brick: &Brick,
        lut: &Lut,
        settings: &'a RenderSettings,
        grid: Option<&MacroGrid>,
        simd: SimdPath,
    ) -> Self {
        let (owned, held) = (&brick.owned, &brick.held);
        let origin = std::array::from_fn(|a| held[a].start as f32);
        let bounds: [[f32; 2]; 3] = std::array::from_fn(|a| [owned[a].start as f32 - 0.5, owned[a].end as f32 - 0.5]);
        let (scale, offset) = geometry.voxel_transform();
        let object = |k: usize| -> [f32; 3] {
            std::array::from_fn(|a| ((bounds[a][k] as f64 - offset[a] as f64) / scale[a] as f64) as f32)
        };
        let grid = grid.map(|g| g.classified(lut));
        Self {
            geometry,
            data,
            origin,
            owned: std::array::from_fn(|a| bounds[a].map(|b| b - origin[a])),
            owned_box: (object(0), object(1)),
            lut: LutSoa::new(lut),
            grid,
            settings,
            simd,
        }
    }

    /// Traces `asked` in packets of consecutive asks, each stopped at early termination.
    fn trace(&self, camera: &Camera, asked: &[Ask]) -> Vec<Partial> {
        use rayon::prelude::*;
        let range = crate::raycast::frame_depth_range(self.geometry, camera);
        let setup = FrameSetup::new(camera, &range, 1.0);
        let scene =
            Scene::brick(self.geometry, self.data, Some(self.origin), &self.lut, self.grid.as_ref(), self.settings);
        let width = camera.viewport.width() as usize;
        let mut out = vec![Partial::default(); asked.len()];
        out.par_chunks_mut(PACKETS_PER_TASK * MAX_LANES).zip(asked.par_chunks(PACKETS_PER_TASK * MAX_LANES)).for_each(
            |(out, asked)| {
                let job = Packets { brick: self, scene: &scene, setup: &setup, width, asked, out };
                simd::dispatch(self.simd, job);
            },
        );
        out
    }
}

/// Packets one rayon task traces (of up to `MAX_LANES` rays each).
const PACKETS_PER_TASK: usize = 32;

impl BrickCaster for CpuBrick<'_> {
    fn partials(&self, camera: &Camera) -> Vec<Partial> {
        // Rays in 4×4 blocks, as the single-node tiles trace them: neighbours share a packet.
        let (w, h) = (camera.viewport.width(), camera.viewport.height());
        let mut order = Vec::with_capacity((w * h) as usize);
        for by in (0..h).step_by(4) {
            for bx in (0..w).step_by(4) {
                for y in by..(by + 4).min(h) {
                    for x in bx..(bx + 4).min(w) {
                        order.push((y * w + x, 0.0, f32::NAN));
                    }
                }
            }
        }
        let traced = self.trace(camera, &order);
        let mut out = vec![Partial::default(); traced.len()];
        for (&(i, _, _), p) in order.iter().zip(traced) {
            out[i as usize] = p;
        }
        out
    }

    fn answer(&self, camera: &Camera, asked: &[Ask]) -> Vec<Partial> {
        self.trace(camera, asked)
    }
}

/// One task's asks, traced on one SIMD path.
struct Packets<'s, 'a> {
    brick: &'s CpuBrick<'a>,
    scene: &'s Scene<'s>,
    setup: &'s FrameSetup,
    width: usize,
    asked: &'s [Ask],
    out: &'s mut [Partial],
}

impl WithSimd for Packets<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn run<S: Simd>(self, s: S) {
        let (sc, b) = (self.scene, self.brick);
        let mut record = OpacityRecord::default();
        for (asked, out) in self.asked.chunks(S::LANES).zip(self.out.chunks_mut(S::LANES)) {
            let (mut u, mut v) = ([0f32; MAX_LANES], [0f32; MAX_LANES]);
            let (mut a_in, mut target) = ([0f32; MAX_LANES], [f32::NAN; MAX_LANES]);
            for (k, &(i, a, t)) in asked.iter().enumerate() {
                let i = i as usize;
                (u[k], v[k]) = ndc(self.setup, i % self.width, i / self.width);
                (a_in[k], target[k]) = (a, t);
            }
            let valid = simd::low_bits(asked.len());
            let mut r = rays(s, self.setup, sc, &u, &v, valid);
            let hit = s.bits(r.hit);
            if hit == 0 {
                continue;
            }
            // The brick's stretch of each ray: from one step before its box (its first
            // sample's predecessor, for the gradient) to one step past it.
            let (b0, b1) = slab(s, r.o, r.d, b.owned_box.0, b.owned_box.1);
            let inside = s.and(r.hit, s.gt(b1, b0));
            let dt = s.splat(sc.dt);
            let k0 = s.sub(s.floor(s.sub(s.div(s.sub(b0, r.t0), dt), s.splat(0.5))), s.splat(1.0));
            let k0 = s.max(k0, s.splat(0.0));
            r.t1 = s.min(r.t1, s.add(b1, dt));
            r.hit = inside;
            let q = PartialAsk { k0, a_in: s.load(&a_in), target: s.load(&target), owned: b.owned };
            let lanes = sc.trace_partial(s, &r, &q, &mut record).unpack(s, hit, s.bits(inside));
            out.copy_from_slice(&lanes[..out.len()]);
        }
    }
}
