//! Sort-last compositing (thesis 3.2.7, 5.2): each brick of a [`KdTree`] renders its part of
//! every ray, and the parts are composited in visibility order into the frame one node would
//! render. This module holds the compositing rules and an in-process renderer over bricks; the
//! ranks of an MPI job exchange the same [`Partial`]s.
//!
//! The rules, per pixel, bricks front to back (A: the opacity gathered in front):
//! - color and normal: `over`, each brick's part scaled by (1 − A);
//! - early termination: the brick in which A reaches it is asked again, from its A, to stop
//!   there; the bricks behind it are dropped;
//! - entry: the first brick's entry, its opacity A + (1 − A)·a_entry;
//! - exit: the last brick's exit;
//! - midpoint: halfway between those two;
//! - peak and gradient: the largest over the bricks, the front one of equals (a brick's first
//!   gradient is against the sample before it, read from its ghost layer);
//! - threshold, relative threshold and entry/exit mean: the target opacity comes from the
//!   totals (the level, r · A_total, or the mean of the entry's and the total), the brick
//!   whose part crosses it is asked for the crossing from its A, and exit stands in where
//!   nothing crosses.
//!
//! So the samples composited are the whole ray's, in its order; only the order of float
//! operations differs (products of brick opacities against one running sum).

use crate::bricks::KdTree;
use crate::raycast::{render_pixels, RayResult, Reference, RenderOutput, RenderSettings, HOLE_ALPHA};
use glam::DVec3;
use reprojection::{Camera, DepthHeuristic};

/// One ray's part in one brick.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Partial {
    /// The ray meets the volume's box.
    pub hit: bool,
    /// Premultiplied color added, and the opacity gathered after the brick (from the opacity
    /// the brick was asked to start from).
    pub rgba: [f32; 4],
    pub normal: [f32; 3],
    /// (t, opacity after) of the first non-transparent sample.
    pub entry: Option<(f32, f32)>,
    pub exit: Option<f32>,
    /// (opacity, t).
    pub peak: Option<(f32, f32)>,
    /// (opacity change, t).
    pub gradient: Option<(f32, f32)>,
    /// Where the gathered opacity first reached the target asked for.
    pub crossed: Option<f32>,
    /// It stopped at early termination.
    pub terminated: bool,
    pub samples: u32,
}

/// Composites one ray's parts. `order`: brick indices front to back; `parts[i]`: brick i's
/// part started from 0; `ask(i, a, target)`: brick i's part again, started from `a`, stopping
/// at early termination, noting where `target` is reached.
pub fn composite(
    order: &[usize],
    parts: &[Partial],
    s: &RenderSettings,
    ask: impl Fn(usize, f32, Option<f32>) -> Partial,
) -> RayResult {
    let hit = parts.iter().any(|p| p.hit);
    if !hit {
        return RayResult::MISS;
    }
    // (brick, opacity in front, its part in whole-ray terms)
    let mut used: Vec<(usize, f32, Partial)> = Vec::with_capacity(order.len());
    let mut a = 0f32;
    let mut samples = 0;
    for &i in order {
        let p = parts[i];
        samples += p.samples;
        if p.samples == 0 {
            continue;
        }
        if a + (1.0 - a) * p.rgba[3] >= s.early_termination {
            let q = ask(i, a, None);
            samples += q.samples;
            used.push((i, a, q));
            a = q.rgba[3];
            break;
        }
        let scale = 1.0 - a;
        let q = Partial {
            rgba: [p.rgba[0] * scale, p.rgba[1] * scale, p.rgba[2] * scale, a + scale * p.rgba[3]],
            normal: p.normal.map(|n| n * scale),
            entry: p.entry.map(|(t, e)| (t, a + scale * e)),
            ..p
        };
        used.push((i, a, q));
        a = q.rgba[3];
    }
    let mut rgba = [0f32, 0.0, 0.0, a];
    let mut normal = [0f32; 3];
    let (mut entry, mut exit, mut peak, mut gradient) = (None, None, None::<(f32, f32)>, None::<(f32, f32)>);
    for (_, _, q) in &used {
        for k in 0..3 {
            rgba[k] += q.rgba[k];
            normal[k] += q.normal[k];
        }
        entry = entry.or(q.entry);
        exit = q.exit.or(exit);
        if let Some(p) = q.peak.filter(|p| peak.is_none_or(|b| p.0 > b.0)) {
            peak = Some(p);
        }
        if let Some(g) = q.gradient.filter(|g| gradient.is_none_or(|b| g.0 > b.0)) {
            gradient = Some(g);
        }
    }
    let entry_t = entry.map(|e| e.0);
    // The brick whose part reaches `target`, asked where.
    let cross = |target: f32| -> Option<f32> {
        let &(i, before, _) = used.iter().find(|(_, before, q)| *before < target && q.rgba[3] >= target)?;
        ask(i, before, Some(target)).crossed
    };
    let depth_t = if a < HOLE_ALPHA {
        None
    } else {
        match s.heuristic {
            DepthHeuristic::Entry => entry_t,
            DepthHeuristic::Exit => exit,
            DepthHeuristic::Midpoint => entry_t.zip(exit).map(|(e, x)| (e + x) * 0.5),
            DepthHeuristic::Peak => peak.map(|p| p.1),
            DepthHeuristic::Gradient => gradient.map(|g| g.1),
            DepthHeuristic::Threshold => cross(s.threshold).or(exit),
            DepthHeuristic::RelativeThreshold => cross(s.relative_threshold * a).or(exit),
            DepthHeuristic::EntryExitMean => cross((entry.map_or(0.0, |e| e.1) + a) * 0.5).or(exit),
        }
    };
    RayResult { rgba, hit, depth_t, samples, normal, segments: Default::default() }
}

/// Why a frame cannot be rendered over bricks.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum SortLastError {
    #[error("sort-last compositing takes front-to-back sampled rays: {0}")]
    Settings(&'static str),
}

/// Checks that `s` composites over bricks: front to back, sampled (not pre-integrated), one
/// layer, and a step of at most one voxel (the sample before a brick lies in its ghost layer).
pub fn check_settings(s: &RenderSettings) -> Result<(), SortLastError> {
    use crate::raycast::Compositing;
    if s.compositing != Compositing::FrontToBack {
        return Err(SortLastError::Settings("not MIP"));
    }
    if s.preintegrated {
        return Err(SortLastError::Settings("not pre-integrated"));
    }
    if s.layers.max() > 1 {
        return Err(SortLastError::Settings("one layer"));
    }
    if s.step_voxels > 1.0 {
        return Err(SortLastError::Settings("a step of at most one voxel"));
    }
    Ok(())
}

/// Renders `camera`'s frame over `bricks` (one reference caster per brick, in `tree`'s brick
/// order) and composites it, in process, by the protocol MPI ranks follow: every brick's parts,
/// then the asks until none is left. The frame one node renders with the same settings.
pub fn render(
    geometry: &crate::volume::Volume,
    tree: &KdTree,
    bricks: &[Reference<'_>],
    s: &RenderSettings,
    camera: &Camera,
) -> Result<RenderOutput, SortLastError> {
    check_settings(s)?;
    let order = tree.front_to_back(eye_voxel(geometry, camera));
    let parts: Vec<Vec<Partial>> = bricks.iter().map(|b| partials(b, camera)).collect();
    let mut answers = Answers::default();
    loop {
        let asked = missing(&order, &parts, s, &answers);
        if asked.iter().all(|q| q.is_empty()) {
            break;
        }
        for (b, q) in asked.iter().enumerate() {
            answers.insert(b, q, &answer(&bricks[b], camera, q));
        }
    }
    Ok(composite_frame(geometry, camera, s, &order, &parts, &answers))
}

/// The eye in the volume's continuous voxel coordinates (where the k-d tree's planes are).
pub fn eye_voxel(geometry: &crate::volume::Volume, camera: &Camera) -> [f64; 3] {
    let eye = camera.view.inverse().transform_point3(DVec3::ZERO);
    let (scale, offset) = geometry.voxel_transform();
    std::array::from_fn(|a| eye[a] * scale[a] as f64 + offset[a] as f64)
}

/// Floats per [`Partial`] on the wire.
pub const PARTIAL_FLOATS: usize = 18;

impl Partial {
    /// Flat floats for an MPI buffer (NaN for an absent value).
    pub fn encode(&self, out: &mut Vec<f32>) {
        let o = |v: Option<f32>| v.unwrap_or(f32::NAN);
        let (e, p, g) = (self.entry, self.peak, self.gradient);
        out.extend_from_slice(&[
            self.hit as u8 as f32,
            self.rgba[0],
            self.rgba[1],
            self.rgba[2],
            self.rgba[3],
            self.normal[0],
            self.normal[1],
            self.normal[2],
            o(e.map(|e| e.0)),
            o(e.map(|e| e.1)),
            o(self.exit),
            o(p.map(|p| p.0)),
            o(p.map(|p| p.1)),
            o(g.map(|g| g.0)),
            o(g.map(|g| g.1)),
            o(self.crossed),
            self.terminated as u8 as f32,
            self.samples as f32,
        ]);
    }

    pub fn decode(f: &[f32]) -> Self {
        let o = |v: f32| (!v.is_nan()).then_some(v);
        let two = |a: f32, b: f32| o(a).zip(o(b));
        Self {
            hit: f[0] > 0.5,
            rgba: [f[1], f[2], f[3], f[4]],
            normal: [f[5], f[6], f[7]],
            entry: two(f[8], f[9]),
            exit: o(f[10]),
            peak: two(f[11], f[12]),
            gradient: two(f[13], f[14]),
            crossed: o(f[15]),
            terminated: f[16] > 0.5,
            samples: f[17] as u32,
        }
    }
}

/// A brick's part of every pixel's ray (row-major), started from nothing.
pub fn partials(caster: &Reference<'_>, camera: &Camera) -> Vec<Partial> {
    use rayon::prelude::*;
    let ray = crate::raycast::pixel_rays(camera);
    (0..(camera.viewport.width() * camera.viewport.height()) as usize)
        .into_par_iter()
        .map(|i| {
            let (o, d) = ray(i);
            caster.trace_partial(o, d, 0.0, false, None)
        })
        .collect()
}

/// A brick asked again: (pixel, opacity in front, target opacity or NaN).
pub type Ask = (u32, f32, f32);

/// Bricks' answers to asks, by brick and ask.
#[derive(Default)]
pub struct Answers(std::collections::HashMap<(usize, u32, u32, u32), Partial>);

impl Answers {
    fn key(b: usize, (i, a, t): Ask) -> (usize, u32, u32, u32) {
        (b, i, a.to_bits(), t.to_bits())
    }

    /// Takes brick `b`'s answers to `asked`, in order.
    pub fn insert(&mut self, b: usize, asked: &[Ask], answers: &[Partial]) {
        for (q, a) in asked.iter().zip(answers) {
            self.0.insert(Self::key(b, *q), *a);
        }
    }

    fn get(&self, b: usize, q: Ask) -> Option<Partial> {
        self.0.get(&Self::key(b, q)).copied()
    }
}

/// The asks each brick must still answer before the frame whose parts are
/// `parts[brick][pixel]` can be composited: empty when none. The asks for a threshold come
/// once early termination's are answered, so a frame takes at most two rounds.
pub fn missing(order: &[usize], parts: &[Vec<Partial>], s: &RenderSettings, answers: &Answers) -> Vec<Vec<Ask>> {
    use rayon::prelude::*;
    let pixels = parts.first().map_or(0, |p| p.len());
    let new: Vec<(usize, Ask)> = (0..pixels)
        .into_par_iter()
        .flat_map_iter(|i| {
            let ray: Vec<Partial> = parts.iter().map(|p| p[i]).collect();
            let new = std::cell::RefCell::new(vec![]);
            composite(order, &ray, s, |b, a, target| {
                let q = (i as u32, a, target.unwrap_or(f32::NAN));
                answers.get(b, q).unwrap_or_else(|| {
                    new.borrow_mut().push((b, q));
                    Partial::default()
                })
            });
            new.into_inner()
        })
        .collect();
    let mut asked = vec![Vec::new(); parts.len()];
    for (b, q) in new {
        asked[b].push(q);
    }
    asked
}

/// Answers `asked` for one brick.
pub fn answer(caster: &Reference<'_>, camera: &Camera, asked: &[Ask]) -> Vec<Partial> {
    let ray = crate::raycast::pixel_rays(camera);
    asked
        .iter()
        .map(|&(i, a, t)| {
            let (o, d) = ray(i as usize);
            caster.trace_partial(o, d, a, true, (!t.is_nan()).then_some(t))
        })
        .collect()
}

/// The frame from every brick's parts, once [`missing`] asks nothing more of `answers`.
pub fn composite_frame(
    geometry: &crate::volume::Volume,
    camera: &Camera,
    s: &RenderSettings,
    order: &[usize],
    parts: &[Vec<Partial>],
    answers: &Answers,
) -> RenderOutput {
    let deferred = s.shading.filter(|_| s.deferred());
    render_pixels(geometry, camera, s.depth_precision, deferred, 1, |i, _, _| {
        let ray: Vec<Partial> = parts.iter().map(|p| p[i]).collect();
        composite(order, &ray, s, |b, a, target| {
            answers.get(b, (i as u32, a, target.unwrap_or(f32::NAN))).unwrap_or_default()
        })
    })
}
