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
//!   nothing crosses. Each part brings the steps of its opacity from where it reaches the
//!   target its own totals give ([`Partial::own`]), from the opacity it started at: where the
//!   opacity in front is that one and the ray's target falls in those steps, they answer, and
//!   nothing is asked.
//!
//! So the samples composited are the whole ray's, in its order; only the order of float
//! operations differs (products of brick opacities against one running sum).

use crate::bricks::KdTree;
use crate::raycast::heuristics::target_opacity;
use crate::raycast::{render_results, RayResult, Reference, RenderOutput, RenderSettings, ResultFrame, HOLE_ALPHA};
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
    /// The steps at which this part's opacity rose, from the first that reaches the target a
    /// threshold heuristic would take if this part ended the ray (the level; r · its opacity;
    /// the mean of its entry's opacity and its own). A ray's target is never below that one
    /// when nothing lies in front, so these answer the asks of every ray only this brick
    /// sampled, and of most whose crossing falls in their first brick.
    pub own: Option<OwnSteps>,
    /// It stopped at early termination.
    pub terminated: bool,
    pub samples: u32,
}

impl Partial {
    /// Whether this part, asked again from opacity `a` in front, would be itself: nothing lay
    /// in front of it, and it stopped at early termination already.
    pub fn stopped_from(&self, a: f32) -> bool {
        a == 0.0 && self.terminated
    }

    /// Whether the ray ends in this brick, `a` in front of it: where the part reached early
    /// termination from 0 it reaches it from any `a` (1 − (1 − a)·Π(1 − α) only grows with
    /// `a`), whatever the rounding of one product says.
    pub fn ends_from(&self, a: f32, s: &RenderSettings) -> bool {
        self.samples > 0 && (self.terminated || a + (1.0 - a) * self.rgba[3] >= s.early_termination)
    }
}

/// Opacity steps a part brings ([`Partial::own`]).
pub const OWN_STEPS: usize = 3;

/// A run of the steps at which a part's opacity rose, in order, with the opacity before the
/// first. The first sample at which the opacity reaches a target is the one step whose opacity
/// before lies below the target and after at or above it, so a target inside the run is
/// answered exactly, in the float operations of the trace that recorded it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OwnSteps {
    /// The opacity before the first step.
    pub from: f32,
    /// (t, opacity after) of each step; NaN past the last.
    pub steps: [(f32, f32); OWN_STEPS],
}

impl OwnSteps {
    /// Where the opacity first reaches `target`, if this run holds it.
    pub fn crossing(&self, target: f32) -> Option<f32> {
        // Below the target, NaN being neither.
        if self.from.partial_cmp(&target) != Some(std::cmp::Ordering::Less) {
            return None;
        }
        self.steps.iter().take_while(|s| !s.0.is_nan()).find(|s| s.1 >= target).map(|s| s.0)
    }

    /// The run from a part's (t, opacity after) at each sample in order, started from
    /// `a_in`: its first [`OWN_STEPS`] rises from the first that reaches `target`. None where
    /// nothing reaches it, or `a_in` already does (the ask then answers the first sample).
    pub fn record(a_in: f32, target: f32, samples: impl IntoIterator<Item = (f32, f32)>) -> Option<Self> {
        if a_in.partial_cmp(&target) != Some(std::cmp::Ordering::Less) {
            return None;
        }
        let mut run = Self { from: a_in, steps: [(f32::NAN, f32::NAN); OWN_STEPS] };
        let (mut before, mut n) = (a_in, 0);
        for (t, after) in samples {
            if after <= before {
                continue;
            }
            if n == 0 && after < target {
                before = after;
                continue;
            }
            if n == 0 {
                run.from = before;
            }
            run.steps[n] = (t, after);
            n += 1;
            before = after;
            if n == OWN_STEPS {
                break;
            }
        }
        (n > 0).then_some(run)
    }
}

/// Composites one ray's parts. `order`: brick indices front to back; `part(i)`: brick i's
/// part started from 0, stopped at early termination;
/// `ask(i, a, target)`: brick i's part again, started from `a`, stopping at early
/// termination, noting where `target` is reached. Reads each part once, and allocates nothing
/// up to 16 bricks: it runs per pixel.
pub fn composite(
    order: &[usize],
    part: impl Fn(usize) -> Partial,
    s: &RenderSettings,
    ask: impl Fn(usize, f32, Option<f32>) -> Partial,
) -> RayResult {
    let mut hit = false;
    let mut a = 0f32;
    let mut samples = 0;
    let mut rgba = [0f32; 4];
    let mut normal = [0f32; 3];
    let (mut entry, mut exit, mut peak, mut gradient) = (None, None, None::<(f32, f32)>, None::<(f32, f32)>);
    // (brick, opacity after it, its opacity steps if they started from the opacity in front)
    // of each brick that sampled, in order: where a target opacity is reached, without reading
    // the parts again. The last is the brick early termination falls in, if it does.
    let mut steps: smallvec::SmallVec<[(usize, f32, Option<OwnSteps>); 16]> = smallvec::SmallVec::new();
    for &i in order {
        let p = part(i);
        hit |= p.hit;
        samples += p.samples;
        if p.samples == 0 {
            continue;
        }
        let stop = p.ends_from(a, s);
        let q = if stop {
            let q = if p.stopped_from(a) { Partial { samples: 0, ..p } } else { ask(i, a, None) };
            samples += q.samples;
            q
        } else {
            let scale = 1.0 - a;
            Partial {
                rgba: [p.rgba[0] * scale, p.rgba[1] * scale, p.rgba[2] * scale, a + scale * p.rgba[3]],
                normal: p.normal.map(|n| n * scale),
                entry: p.entry.map(|(t, e)| (t, a + scale * e)),
                ..p
            }
        };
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
        // A stop's answer started from `a`, a part from 0.
        let own = if stop || a == 0.0 { q.own } else { None };
        a = q.rgba[3];
        steps.push((i, a, own));
        if stop {
            break;
        }
    }
    if !hit {
        return RayResult::MISS;
    }
    rgba[3] = a;
    // The brick whose part reaches `target`, asked where, from the opacity in front of it.
    let cross = |target: f32| -> Option<f32> {
        let mut before = 0f32;
        for &(i, after, own) in &steps {
            if before < target && after >= target {
                if let Some(t) = own.and_then(|o| o.crossing(target)) {
                    return Some(t);
                }
                return ask(i, before, Some(target)).crossed;
            }
            before = after;
        }
        None
    };
    let ray = Composited { alpha: a, entry, exit, peak_t: peak.map(|p| p.1), gradient_t: gradient.map(|g| g.1) };
    let depth_t = ray.depth_t(s, cross);
    RayResult { rgba, hit, depth_t, samples, normal, segments: Default::default() }
}

/// What a depth heuristic picks from, of a ray composited over every brick.
struct Composited {
    alpha: f32,
    /// (t, opacity after).
    entry: Option<(f32, f32)>,
    exit: Option<f32>,
    peak_t: Option<f32>,
    gradient_t: Option<f32>,
}

impl Composited {
    /// A threshold heuristic's target opacity: the level, r · the ray's opacity, or the mean
    /// of the first entry's and the ray's.
    fn target(&self, s: &RenderSettings) -> f32 {
        let entry = self.entry.map(|e| e.1);
        target_opacity(s.heuristic, s.threshold, s.relative_threshold, entry, self.alpha).unwrap_or(s.threshold)
    }

    /// The heuristic's depth point; `cross(target)`: where the opacity reaches `target`. None
    /// where the ray is a hole.
    fn depth_t(&self, s: &RenderSettings, cross: impl FnOnce(f32) -> Option<f32>) -> Option<f32> {
        if self.alpha < HOLE_ALPHA {
            return None;
        }
        let entry_t = self.entry.map(|e| e.0);
        match s.heuristic {
            DepthHeuristic::Entry => entry_t,
            DepthHeuristic::Exit => self.exit,
            DepthHeuristic::Midpoint => entry_t.zip(self.exit).map(|(e, x)| (e + x) * 0.5),
            DepthHeuristic::Peak => self.peak_t,
            DepthHeuristic::Gradient => self.gradient_t,
            DepthHeuristic::Threshold | DepthHeuristic::RelativeThreshold | DepthHeuristic::EntryExitMean => {
                cross(self.target(s)).or(self.exit)
            }
        }
    }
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

/// Renders `camera`'s frame over `bricks` (one caster per brick, in `tree`'s brick
/// order) and composites it, in process, by the protocol MPI ranks follow: every brick's parts,
/// then the asks until none is left. The frame one node renders with the same settings.
pub fn render(
    geometry: &crate::volume::Volume,
    tree: &KdTree,
    bricks: &[impl BrickCaster],
    s: &RenderSettings,
    camera: &Camera,
) -> Result<RenderOutput, SortLastError> {
    let (order, parts) = order_and_parts(geometry, tree, bricks, s, camera)?;
    let mut c = Compositor::new(geometry, camera, s, order, parts.into_iter().map(Parts::dense).collect());
    loop {
        let asked = c.next();
        if asked.iter().all(|q| q.is_empty()) {
            break;
        }
        for (b, q) in asked.iter().enumerate() {
            c.insert(b, q, &bricks[b].answer(camera, q));
        }
    }
    Ok(c.finish())
}

/// What both in-process renderers start from: the visibility order and every brick's parts.
fn order_and_parts(
    geometry: &crate::volume::Volume,
    tree: &KdTree,
    bricks: &[impl BrickCaster],
    s: &RenderSettings,
    camera: &Camera,
) -> Result<(Vec<usize>, Vec<Vec<Partial>>), SortLastError> {
    check_settings(s)?;
    let order = tree.front_to_back(eye_voxel(geometry, camera));
    let parts = bricks.iter().map(|c| c.partials(camera)).collect();
    Ok((order, parts))
}

/// The eye in the volume's continuous voxel coordinates (where the k-d tree's planes are).
pub fn eye_voxel(geometry: &crate::volume::Volume, camera: &Camera) -> [f64; 3] {
    let eye = camera.view.inverse().transform_point3(DVec3::ZERO);
    let (scale, offset) = geometry.voxel_transform();
    std::array::from_fn(|a| eye[a] * scale[a] as f64 + offset[a] as f64)
}

/// Floats per [`Partial`] on the wire.
pub const PARTIAL_FLOATS: usize = 19 + 2 * OWN_STEPS;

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
        let own = self.own.unwrap_or(OwnSteps { from: f32::NAN, steps: [(f32::NAN, f32::NAN); OWN_STEPS] });
        out.push(own.from);
        for (t, a) in own.steps {
            out.extend_from_slice(&[t, a]);
        }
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
            own: o(f[18]).map(|from| OwnSteps { from, steps: std::array::from_fn(|k| (f[19 + 2 * k], f[20 + 2 * k])) }),
        }
    }
}

/// A brick asked again: (pixel, opacity in front, target opacity or NaN).
pub type Ask = (u32, f32, f32);

/// What traces one brick's parts: [`Reference::brick`], the oracle, or the SIMD caster
/// ([`crate::cpu::brick::CpuBrick`]).
pub trait BrickCaster: Sync {
    /// The brick's part of every pixel's ray (row-major), from opacity 0, stopped at early
    /// termination: a ray that reaches it here from 0 ends here from any opacity in front, so
    /// nothing past that point is ever composited, and where nothing lies in front the part
    /// is the whole answer.
    fn partials(&self, camera: &Camera) -> Vec<Partial>;
    /// The asked parts, in order: each from its opacity in front, stopped at early
    /// termination, noting where its target (unless NaN) is reached.
    fn answer(&self, camera: &Camera, asked: &[Ask]) -> Vec<Partial>;
}

impl BrickCaster for Reference<'_> {
    fn partials(&self, camera: &Camera) -> Vec<Partial> {
        use rayon::prelude::*;
        let ray = crate::raycast::pixel_rays(camera);
        (0..(camera.viewport.width() * camera.viewport.height()) as usize)
            .into_par_iter()
            .map(|i| {
                let (o, d) = ray(i);
                self.trace_partial(o, d, 0.0, None)
            })
            .collect()
    }

    fn answer(&self, camera: &Camera, asked: &[Ask]) -> Vec<Partial> {
        use rayon::prelude::*;
        let ray = crate::raycast::pixel_rays(camera);
        asked
            .par_iter()
            .map(|&(i, a, t)| {
                let (o, d) = ray(i as usize);
                self.trace_partial(o, d, a, (!t.is_nan()).then_some(t))
            })
            .collect()
    }
}

/// Bricks' answers to asks: per brick, each round's asks in pixel order with their answers.
/// Looked up by binary search: a hash map of them was half of the last round's walk (its
/// 78 000 entries at 1080p miss the cache).
#[derive(Default)]
struct Answers(Vec<Vec<(Vec<Ask>, Vec<Partial>)>>);

impl Answers {
    /// Takes brick `b`'s answers to `asked`, in order.
    fn insert(&mut self, b: usize, asked: &[Ask], answers: &[Partial]) {
        if self.0.len() <= b {
            self.0.resize_with(b + 1, Vec::new);
        }
        let mut round: Vec<(Ask, Partial)> = asked.iter().copied().zip(answers.iter().copied()).collect();
        // Compositor::next asks in pixel order; anyone else's order is made so.
        if !round.is_sorted_by_key(|(q, _)| q.0) {
            round.sort_by_key(|(q, _)| q.0);
        }
        self.0[b].push(round.into_iter().unzip());
    }

    fn get(&self, b: usize, (i, a, t): Ask) -> Option<Partial> {
        let same = |x: f32, y: f32| x.to_bits() == y.to_bits();
        self.0.get(b)?.iter().find_map(|(asked, answers)| {
            let from = asked.partition_point(|q| q.0 < i);
            let k = asked[from..].iter().take_while(|q| q.0 == i).position(|q| same(q.1, a) && same(q.2, t))?;
            Some(answers[from + k])
        })
    }
}

/// Rank 0's side of direct send: composites a frame from every brick's parts in rounds of
/// asks ([`Compositor::next`] until it asks nothing). Each round writes every pixel it can
/// finish into the frame and asks for the rest; a pixel that asked nothing is final (answers
/// only grow), so each round after the first walks only the pixels that asked in the round
/// before, and no walk over the whole frame follows the last.
pub struct Compositor<'a> {
    s: &'a RenderSettings,
    order: Vec<usize>,
    parts: Vec<Parts>,
    answers: Answers,
    /// The pixels that asked last round; `None` before the first.
    among: Option<Vec<u32>>,
    frame: ResultFrame<'a>,
}

impl<'a> Compositor<'a> {
    /// `order`: the bricks front to back; `parts[brick]`: its parts.
    pub fn new(
        geometry: &crate::volume::Volume,
        camera: &'a Camera,
        s: &'a RenderSettings,
        order: Vec<usize>,
        parts: Vec<Parts>,
    ) -> Self {
        let frame = ResultFrame::new(geometry, camera, s);
        Self { s, order, parts, answers: Answers::default(), among: None, frame }
    }

    /// Writes the pixels that need nothing more, and returns what each brick must still
    /// answer for the others: empty when nothing. The asks for a threshold come once early
    /// termination's are answered, so a frame takes at most two rounds.
    pub fn next(&mut self) -> Vec<Vec<Ask>> {
        let new = self.walk(true);
        // In pixel order, as the walk went: each pixel's asks are together.
        let mut asked_by: Vec<u32> = new.iter().map(|(_, q)| q.0).collect();
        asked_by.dedup();
        self.among = Some(asked_by);
        let mut asked = vec![Vec::new(); self.parts.len()];
        for (b, q) in new {
            asked[b].push(q);
        }
        asked
    }

    /// Takes brick `b`'s answers to `asked`, in order.
    pub fn insert(&mut self, b: usize, asked: &[Ask], answers: &[Partial]) {
        self.answers.insert(b, asked, answers)
    }

    /// The frame. Pixels still waiting (when the caller stopped asking early) are composited
    /// with a part that adds nothing in place of each missing answer.
    pub fn finish(mut self) -> RenderOutput {
        if self.among.as_ref().is_some_and(|a| !a.is_empty()) {
            self.walk(false);
        }
        self.frame.finish()
    }

    /// Composites the pixels that asked last round (all, before the first) and writes each
    /// one whose answers are all here. `ask`: a missing answer is asked for, and its pixel
    /// waits; otherwise a part that adds nothing stands in, and every pixel is written.
    fn walk(&mut self, ask: bool) -> Vec<(usize, Ask)> {
        let Self { s, order, parts, answers, among, frame } = self;
        frame.write(among.as_deref(), |i, new| {
            let new = std::cell::RefCell::new(new);
            composite(
                order,
                |b| parts[b].get(i),
                s,
                |b, a, target| {
                    let q = (i as u32, a, target.unwrap_or(f32::NAN));
                    answers.get(b, q).unwrap_or_else(|| {
                        if ask {
                            new.borrow_mut().push((b, q));
                        }
                        Partial::default()
                    })
                },
            )
        })
    }
}

// Binary swap (Ma et al. 1994; IceT's default). The image is split among the ranks, not
// gathered at one: each round, partners exchange halves of what they hold and fold the half
// they keep. Folding must not depend on the order partners meet, so each brick first finishes
// its part in whole-ray terms, and the part carries its place in visibility order:
// 1. a chain in visibility order passes each brick the opacity in front of it ([`next_front`]);
//    where early termination falls in a brick, it asks itself again from there, and the chain
//    tells the bricks behind that the ray is done;
// 2. for relative threshold and entry/exit mean, the totals (the ray's opacity, the first
//    entry's) are reduced over the ranks ([`Totals`]), and the brick a target falls in asks
//    itself where;
// 3. the [`Piece`]s fold in any order ([`fold`]): color and normal add, opacity is the largest
//    (it only grows along the ray), entry is the front brick's, exit the back one's, peak and
//    gradient the largest (the front one of equals).
// The samples are the single node's; only the sums of color run in another order.

/// A per-pixel record that travels between ranks as floats ([`encode_sparse`]).
pub trait WireRecord: Copy + Default + PartialEq {
    /// Floats per record.
    const FLOATS: usize;
    fn encode(&self, out: &mut Vec<f32>);
    fn decode(f: &[f32]) -> Self;
    /// Besides the default, the record most pixels hold (for parts and pieces: a ray that met
    /// the box and nothing else here), sent as its state alone.
    fn common() -> Self;
}

impl WireRecord for Partial {
    const FLOATS: usize = PARTIAL_FLOATS;
    fn encode(&self, out: &mut Vec<f32>) {
        Partial::encode(self, out)
    }
    fn decode(f: &[f32]) -> Self {
        Partial::decode(f)
    }
    fn common() -> Self {
        Partial { hit: true, ..Default::default() }
    }
}

impl WireRecord for Piece {
    const FLOATS: usize = PIECE_FLOATS;
    fn encode(&self, out: &mut Vec<f32>) {
        Piece::encode(self, out)
    }
    fn decode(f: &[f32]) -> Self {
        Piece::decode(f)
    }
    fn common() -> Self {
        Piece { hit: true, ..Default::default() }
    }
}

/// Records as floats, sparse: a 2-bit state per pixel (0 the default record, 1 the common
/// one, 2 the record follows), 16 to a word (its bits carried in an f32), then the full
/// records. Most of a brick's pixels hold nothing (the brick covers a part of the image), so
/// this sends a fraction of the dense 18 or 21 floats a pixel. Lossless: a record is sent
/// whole unless it equals one of the two exactly.
pub fn encode_sparse<T: WireRecord>(records: &[T]) -> Vec<f32> {
    let words = records.len().div_ceil(16);
    let mut out = vec![0f32; words];
    for (w, chunk) in records.chunks(16).enumerate() {
        let mut bits = 0u32;
        for (k, r) in chunk.iter().enumerate() {
            let state = if *r == T::default() {
                0
            } else if *r == T::common() {
                1
            } else {
                2
            };
            bits |= state << (2 * k);
        }
        out[w] = f32::from_bits(bits);
    }
    for r in records {
        if *r != T::default() && *r != T::common() {
            r.encode(&mut out);
        }
    }
    out
}

/// Records as [`encode_sparse`] sends them, read in place: a 2-bit state per pixel, and only
/// the records that are neither the default nor the common one, decoded when read. At 1080p a
/// brick's dense parts are 180 MB: decoding three of them into fresh memory (page faults,
/// mostly) was most of rank 0's direct-send composite. `composite` reads each part once.
pub struct Sparse<T> {
    /// 16 states to a word; a state's high bit is set when its record follows.
    states: Vec<u32>,
    /// Per word, the index of its first record that follows.
    starts: Vec<u32>,
    records: Records<T>,
    len: usize,
}

enum Records<T> {
    Decoded(Vec<T>),
    /// The message itself, its records from `at` on.
    Wire {
        floats: Vec<f32>,
        at: usize,
    },
}

/// One brick's parts of every pixel.
pub type Parts = Sparse<Partial>;

/// Of each 2-bit state, the high bit: set for state 2 (the record follows).
const FOLLOWS: u32 = 0xAAAA_AAAA;

impl<T: WireRecord> Sparse<T> {
    /// Records kept as they are, every one "follows".
    pub fn dense(records: Vec<T>) -> Self {
        let words = records.len().div_ceil(16);
        let starts = (0..words).map(|w| (16 * w) as u32).collect();
        Self { states: vec![FOLLOWS; words], starts, len: records.len(), records: Records::Decoded(records) }
    }

    /// The `n` records of [`encode_sparse`]'s `f`, or `None` when `f` is not such an encoding.
    pub fn from_wire(f: Vec<f32>, n: usize) -> Option<Self> {
        let words = n.div_ceil(16);
        let states: Vec<u32> = f.get(..words)?.iter().map(|w| w.to_bits()).collect();
        let mut starts = Vec::with_capacity(words);
        let mut follow = 0usize;
        for (w, &bits) in states.iter().enumerate() {
            // States past the n-th pixel are not read: the last word keeps only its own.
            let used = n - 16 * w;
            let mask = if used >= 16 { u32::MAX } else { (1u32 << (2 * used)) - 1 };
            let bits = bits & mask;
            // State 3: both bits of a pair set.
            if bits & (bits >> 1) & (FOLLOWS >> 1) != 0 {
                return None;
            }
            starts.push(follow as u32);
            follow += (bits & FOLLOWS).count_ones() as usize;
        }
        if f.len() - words != follow * T::FLOATS {
            return None;
        }
        Some(Self { states, starts, records: Records::Wire { floats: f, at: words }, len: n })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Pixel `i`'s record.
    #[inline]
    pub fn get(&self, i: usize) -> T {
        let (w, k) = (i / 16, i % 16);
        let bits = self.states[w];
        match (bits >> (2 * k)) & 3 {
            0 => T::default(),
            1 => T::common(),
            _ => {
                let before = bits & FOLLOWS & ((1u32 << (2 * k)) - 1);
                let r = self.starts[w] as usize + before.count_ones() as usize;
                match &self.records {
                    Records::Decoded(v) => v[r],
                    Records::Wire { floats, at } => T::decode(&floats[at + r * T::FLOATS..][..T::FLOATS]),
                }
            }
        }
    }

    pub fn iter(&self) -> impl Iterator<Item = T> + '_ {
        (0..self.len).map(|i| self.get(i))
    }
}

/// The chain's mark for "the ray terminated in front of this brick".
pub const DONE: f32 = -1.0;

/// One brick's finished part of one ray, in whole-ray terms.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Piece {
    pub hit: bool,
    /// Premultiplied color added by the brick.
    pub color: [f32; 3],
    /// The opacity after the brick (0 where it added nothing).
    pub alpha: f32,
    pub normal: [f32; 3],
    /// (brick's place in visibility order, t, opacity after).
    pub entry: Option<(u32, f32, f32)>,
    /// (place, t).
    pub exit: Option<(u32, f32)>,
    /// (place, opacity, t).
    pub peak: Option<(u32, f32, f32)>,
    /// (place, opacity change, t).
    pub gradient: Option<(u32, f32, f32)>,
    /// Where the target opacity (thresholds) is reached; one brick per ray reaches it.
    pub crossed: Option<f32>,
    pub samples: u32,
}

/// Floats per [`Piece`] on the wire.
pub const PIECE_FLOATS: usize = 21;

impl Piece {
    /// Flat floats for an MPI buffer (NaN for an absent value; places are small integers,
    /// exact in f32).
    pub fn encode(&self, out: &mut Vec<f32>) {
        let n = f32::NAN;
        let (e, x, p, g) = (self.entry, self.exit, self.peak, self.gradient);
        let three = |v: Option<(u32, f32, f32)>| v.map_or([n; 3], |(k, a, b)| [k as f32, a, b]);
        let [c0, c1, c2] = self.color;
        let [n0, n1, n2] = self.normal;
        let ([e0, e1, e2], [p0, p1, p2], [g0, g1, g2]) = (three(e), three(p), three(g));
        let (x0, x1) = x.map_or((n, n), |(k, t)| (k as f32, t));
        out.extend_from_slice(&[
            self.hit as u8 as f32,
            c0,
            c1,
            c2,
            self.alpha,
            n0,
            n1,
            n2,
            e0,
            e1,
            e2,
            x0,
            x1,
            p0,
            p1,
            p2,
            g0,
            g1,
            g2,
            self.crossed.unwrap_or(n),
            self.samples as f32,
        ]);
    }

    pub fn decode(f: &[f32]) -> Self {
        let place = |v: f32| (!v.is_nan()).then_some(v as u32);
        let three = |k: f32, a: f32, b: f32| place(k).map(|k| (k, a, b));
        Self {
            hit: f[0] > 0.5,
            color: [f[1], f[2], f[3]],
            alpha: f[4],
            normal: [f[5], f[6], f[7]],
            entry: three(f[8], f[9], f[10]),
            exit: place(f[11]).map(|k| (k, f[12])),
            peak: three(f[13], f[14], f[15]),
            gradient: three(f[16], f[17], f[18]),
            crossed: (!f[19].is_nan()).then_some(f[19]),
            samples: f[20] as u32,
        }
    }
}

/// The chain's step: the opacity in front of the next brick, per pixel, from the opacity in
/// front of this one (`front`, [`DONE`] where the ray ended) and this brick's parts from 0.
/// The same float operations as [`composite`]'s loop.
pub fn next_front(parts: &[Partial], front: &[f32], s: &RenderSettings) -> Vec<f32> {
    parts
        .iter()
        .zip(front)
        .map(|(p, &a)| {
            if a == DONE || p.samples == 0 {
                a
            } else if p.ends_from(a, s) {
                DONE
            } else {
                a + (1.0 - a) * p.rgba[3]
            }
        })
        .collect()
}

/// A piece's own opacity steps ([`Partial::own`]) from the opacity in front of it, where known.
pub type Own = Option<OwnSteps>;

/// This brick's pieces, from its parts and the opacity in front of it: where early
/// termination falls in the brick, its part again from that opacity, stopped there. `place`:
/// the brick's place in visibility order. With each, the part's own crossing where the part
/// used started from the opacity in front (for [`cross`]).
pub fn pieces(
    caster: &dyn BrickCaster,
    camera: &Camera,
    place: u32,
    parts: &[Partial],
    front: &[f32],
    s: &RenderSettings,
) -> (Vec<Piece>, Vec<Own>) {
    use rayon::prelude::*;
    let ends_here = |p: &Partial, a: f32| a != DONE && p.ends_from(a, s);
    let asked: Vec<Ask> = parts
        .iter()
        .zip(front)
        .enumerate()
        .filter(|(_, (p, &a))| ends_here(p, a) && !p.stopped_from(a))
        .map(|(i, (_, &a))| (i as u32, a, f32::NAN))
        .collect();
    let again = caster.answer(camera, &asked);
    parts
        .par_iter()
        .zip(front)
        .enumerate()
        .map(|(i, (p, &a))| {
            if a == DONE || p.samples == 0 {
                return (Piece { hit: p.hit, ..Default::default() }, None);
            }
            // The asks are in pixel order.
            let q = match ends_here(p, a).then(|| asked.binary_search_by_key(&(i as u32), |q| q.0)) {
                Some(Ok(k)) => Partial { samples: p.samples + again[k].samples, ..again[k] },
                Some(Err(_)) => *p,
                None => {
                    let scale = 1.0 - a;
                    Partial {
                        rgba: [p.rgba[0] * scale, p.rgba[1] * scale, p.rgba[2] * scale, a + scale * p.rgba[3]],
                        normal: p.normal.map(|n| n * scale),
                        entry: p.entry.map(|(t, e)| (t, a + scale * e)),
                        own: p.own.filter(|_| a == 0.0),
                        ..*p
                    }
                }
            };
            let piece = Piece {
                hit: p.hit,
                color: [q.rgba[0], q.rgba[1], q.rgba[2]],
                alpha: q.rgba[3],
                normal: q.normal,
                entry: q.entry.map(|(t, e)| (place, t, e)),
                exit: q.exit.map(|t| (place, t)),
                peak: q.peak.map(|(o, t)| (place, o, t)),
                gradient: q.gradient.map(|(g, t)| (place, g, t)),
                crossed: None,
                samples: q.samples,
            };
            (piece, q.own)
        })
        .unzip()
}

/// What the threshold heuristics' targets need from every brick, reduced over the bricks per
/// pixel: the ray's opacity (the largest piece's), and the first entry's opacity, keyed
/// `2 · place + opacity` so that the smallest key is the front brick's (exact in f64).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Totals {
    pub alpha: Vec<f32>,
    pub entry_key: Vec<f64>,
}

impl Totals {
    /// Whether `s.heuristic`'s target needs the totals (threshold's level is fixed).
    pub fn needed(s: &RenderSettings) -> bool {
        matches!(s.heuristic, DepthHeuristic::RelativeThreshold | DepthHeuristic::EntryExitMean)
    }

    /// One brick's share: reduce `alpha` by max and `entry_key` by min over the bricks.
    pub fn of(pieces: &[Piece]) -> Self {
        Self {
            alpha: pieces.iter().map(|p| p.alpha).collect(),
            entry_key: pieces
                .iter()
                .map(|p| p.entry.map_or(f64::INFINITY, |(k, _, o)| 2.0 * k as f64 + o as f64))
                .collect(),
        }
    }

    /// Pixel `i`'s target opacity, as [`composite`] picks it.
    fn target(&self, s: &RenderSettings, i: usize) -> f32 {
        let k = self.entry_key[i];
        // Only the entry's opacity counts for the target (its t stays unknown here).
        let entry = k.is_finite().then(|| (f32::NAN, (k - 2.0 * (k / 2.0).floor()) as f32));
        Composited { alpha: self.alpha[i], entry, exit: None, peak_t: None, gradient_t: None }.target(s)
    }
}

/// Where a threshold heuristic's target falls in this brick: the piece's own crossing where
/// its target is the ray's, else asked of the brick from the opacity in front of it.
/// `totals`: reduced over the bricks, where [`Totals::needed`].
pub fn cross(
    caster: &dyn BrickCaster,
    camera: &Camera,
    pieces: &mut [Piece],
    own: &[Own],
    front: &[f32],
    s: &RenderSettings,
    totals: Option<&Totals>,
) {
    if !s.heuristic.crosses() {
        return;
    }
    let asked: Vec<Ask> = pieces
        .iter_mut()
        .zip(front)
        .zip(own)
        .enumerate()
        .filter_map(|(i, ((p, &before), own))| {
            let target = totals.map_or(s.threshold, |t| t.target(s, i));
            if !(before != DONE && p.samples > 0 && before < target && p.alpha >= target) {
                return None;
            }
            match own.and_then(|o| o.crossing(target)) {
                Some(t) => {
                    p.crossed = Some(t);
                    None
                }
                None => Some((i as u32, before, target)),
            }
        })
        .collect();
    for (&(i, _, _), q) in asked.iter().zip(caster.answer(camera, &asked)) {
        pieces[i as usize].crossed = q.crossed;
    }
}

/// Folds two bricks' pieces of one ray, in either order.
pub fn fold(a: &Piece, b: &Piece) -> Piece {
    let front = |x: Option<(u32, f32, f32)>, y: Option<(u32, f32, f32)>| match (x, y) {
        (Some(p), Some(q)) => Some(if q.0 < p.0 { q } else { p }),
        (p, q) => p.or(q),
    };
    // The largest, the front one of equals.
    let largest = |x: Option<(u32, f32, f32)>, y: Option<(u32, f32, f32)>| match (x, y) {
        (Some(p), Some(q)) => Some(if q.1 > p.1 || (q.1 == p.1 && q.0 < p.0) { q } else { p }),
        (p, q) => p.or(q),
    };
    Piece {
        hit: a.hit || b.hit,
        color: std::array::from_fn(|k| a.color[k] + b.color[k]),
        alpha: a.alpha.max(b.alpha),
        normal: std::array::from_fn(|k| a.normal[k] + b.normal[k]),
        entry: front(a.entry, b.entry),
        exit: match (a.exit, b.exit) {
            (Some(p), Some(q)) => Some(if q.0 > p.0 { q } else { p }),
            (p, q) => p.or(q),
        },
        peak: largest(a.peak, b.peak),
        gradient: largest(a.gradient, b.gradient),
        crossed: a.crossed.or(b.crossed),
        samples: a.samples + b.samples,
    }
}

/// The ray's result from every brick's pieces folded: what [`composite`] returns.
pub fn finish(p: &Piece, s: &RenderSettings) -> RayResult {
    if !p.hit {
        return RayResult::MISS;
    }
    let ray = Composited {
        alpha: p.alpha,
        entry: p.entry.map(|e| (e.1, e.2)),
        exit: p.exit.map(|x| x.1),
        peak_t: p.peak.map(|p| p.2),
        gradient_t: p.gradient.map(|g| g.2),
    };
    let depth_t = ray.depth_t(s, |_| p.crossed);
    let a = p.alpha;
    let [r, g, b] = p.color;
    RayResult {
        rgba: [r, g, b, a],
        hit: true,
        depth_t,
        samples: p.samples,
        normal: p.normal,
        segments: Default::default(),
    }
}

/// The pixel rows (as a range of pixel indices) rank `r` of `n` holds after binary swap over
/// `pixels`, and the schedule that gets it there: see [`swap_plan`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SwapStep {
    pub partner: usize,
    /// The pixels this rank keeps and folds (the partner's part of them comes in).
    pub keep: std::ops::Range<usize>,
    /// The pixels it sends to the partner (and then no longer holds).
    pub give: std::ops::Range<usize>,
}

/// The ranks that hold pixels after binary swap over `n`: the largest power of two up to `n`.
pub fn swap_ranks(n: usize) -> usize {
    if n == 0 {
        0
    } else {
        1 << (usize::BITS - 1 - n.leading_zeros())
    }
}

/// Binary swap's schedule for rank `r` of `n` over `pixels`. With `n` not a power of two, the
/// ranks past the largest power `p` below it first give all their pixels to rank `r − p` (and
/// hold none after); the first `p` then halve what they hold with partner `r xor 2^k` in
/// round k. Returns the steps and the range `r` holds at the end (empty for the extras).
pub fn swap_plan(r: usize, n: usize, pixels: usize) -> (Vec<SwapStep>, std::ops::Range<usize>) {
    let p = swap_ranks(n);
    let mut steps = Vec::new();
    if r >= p {
        steps.push(SwapStep { partner: r - p, keep: 0..0, give: 0..pixels });
        return (steps, 0..0);
    }
    if r + p < n {
        steps.push(SwapStep { partner: r + p, keep: 0..pixels, give: 0..0 });
    }
    let mut held = 0..pixels;
    let mut bit = 1;
    while bit < p {
        let mid = held.start + (held.end - held.start) / 2;
        let (lower, upper) = (held.start..mid, mid..held.end);
        let partner = r ^ bit;
        let (keep, give) = if r & bit == 0 { (lower, upper) } else { (upper, lower) };
        steps.push(SwapStep { partner, keep: keep.clone(), give });
        held = keep;
        bit <<= 1;
    }
    (steps, held)
}

/// [`render`] by binary swap, in process: the chain, the totals, the crossings, then every
/// rank's [`swap_plan`] folded round by round (brick `r` is rank `r`), as MPI ranks do it.
pub fn render_binary_swap(
    geometry: &crate::volume::Volume,
    tree: &KdTree,
    bricks: &[impl BrickCaster],
    s: &RenderSettings,
    camera: &Camera,
) -> Result<RenderOutput, SortLastError> {
    let n = bricks.len();
    let (order, parts) = order_and_parts(geometry, tree, bricks, s, camera)?;
    let px = parts.first().map_or(0, |p| p.len());
    let mut fronts = vec![Vec::new(); n];
    let mut front = vec![0f32; px];
    for &b in &order {
        let next = next_front(&parts[b], &front, s);
        fronts[b] = std::mem::replace(&mut front, next);
    }
    let place = |b: usize| order.iter().position(|&o| o == b).unwrap() as u32;
    let (mut held, owns): (Vec<Vec<Piece>>, Vec<Vec<Own>>) =
        (0..n).map(|b| pieces(&bricks[b], camera, place(b), &parts[b], &fronts[b], s)).unzip();
    let totals = Totals::needed(s).then(|| {
        let mut t = Totals::of(&held[0]);
        for h in &held[1..] {
            let u = Totals::of(h);
            t.alpha.iter_mut().zip(&u.alpha).for_each(|(a, b)| *a = a.max(*b));
            t.entry_key.iter_mut().zip(&u.entry_key).for_each(|(a, b)| *a = a.min(*b));
        }
        t
    });
    for b in 0..n {
        cross(&bricks[b], camera, &mut held[b], &owns[b], &fronts[b], s, totals.as_ref());
    }
    let plans: Vec<_> = (0..n).map(|r| swap_plan(r, n, px)).collect();
    let p = swap_ranks(n);
    for r in p..n {
        for i in 0..px {
            held[r - p][i] = fold(&held[r - p][i], &held[r][i]);
        }
    }
    let rounds = p.trailing_zeros() as usize;
    for k in 0..rounds {
        let before = held.clone();
        for (r, h) in held.iter_mut().enumerate().take(p) {
            let steps: Vec<&SwapStep> = plans[r].0.iter().filter(|st| st.partner < p).collect();
            let st = steps[k];
            for i in st.keep.clone() {
                h[i] = fold(&before[r][i], &before[st.partner][i]);
            }
        }
    }
    let mut result = vec![RayResult::MISS; px];
    for r in 0..p {
        for i in plans[r].1.clone() {
            result[i] = finish(&held[r][i], s);
        }
    }
    Ok(render_results(geometry, camera, s, |i| result[i]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run of opacity steps starts at the first rise that reaches the target, skips samples
    /// where the opacity stood still, and answers exactly the targets above its opacity before
    /// and at most its last step's: the first sample at or above them.
    #[test]
    fn own_steps_answer_only_targets_inside_their_run() {
        let samples = [(1.0, 0.1), (2.0, 0.1), (3.0, 0.3), (4.0, 0.3), (5.0, 0.6), (6.0, 0.7), (7.0, 0.9)];
        let run = OwnSteps::record(0.0, 0.25, samples).unwrap();
        assert_eq!(run.from, 0.1);
        assert_eq!(run.steps, [(3.0, 0.3), (5.0, 0.6), (6.0, 0.7)]);
        // The first sample at or above each target, as a march from 0 finds it.
        let first = |g: f32| samples.iter().find(|s| s.1 >= g).map(|s| s.0);
        for g in [0.11, 0.25, 0.3, 0.31, 0.6, 0.65, 0.7] {
            assert_eq!(run.crossing(g), first(g), "target {g}");
        }
        // At or below the opacity before the run, or past its last step: not known here.
        for g in [0.05, 0.1, 0.71, 0.9] {
            assert_eq!(run.crossing(g), None, "target {g}");
        }
        // Started at or above the target, or never reaching it: no run.
        assert_eq!(OwnSteps::record(0.3, 0.25, samples), None);
        assert_eq!(OwnSteps::record(0.0, 0.95, samples), None);
        // Fewer rises than a run holds: the rest is NaN, and answers nothing.
        let short = OwnSteps::record(0.0, 0.8, samples).unwrap();
        assert_eq!((short.from, short.steps[0]), (0.7, (7.0, 0.9)));
        assert!(short.steps[1].0.is_nan() && short.crossing(0.95).is_none());
        // On the wire and back.
        let p = Partial { hit: true, samples: 7, own: Some(run), ..Default::default() };
        let mut wire = vec![];
        p.encode(&mut wire);
        assert_eq!(wire.len(), PARTIAL_FLOATS);
        assert_eq!(Partial::decode(&wire), p);
    }

    /// An answer is found by brick, pixel, opacity and target, bit for bit, in any round, and
    /// whatever order the asks came in; one never asked is missing.
    #[test]
    fn answers_are_found_by_their_ask() {
        let part = |r: f32| Partial { hit: true, rgba: [r, 0.0, 0.0, r], samples: 1, ..Default::default() };
        let mut answers = Answers::default();
        // Out of pixel order, and pixel 7 asked twice (stop and crossing).
        let asked = [(9, 0.5, f32::NAN), (7, 0.25, 0.4), (2, 0.0, f32::NAN), (7, 0.25, f32::NAN)];
        answers.insert(2, &asked, &[part(0.1), part(0.2), part(0.3), part(0.4)]);
        answers.insert(2, &[(7, 0.75, 0.8)], &[part(0.5)]);
        assert_eq!(answers.get(2, (7, 0.25, f32::NAN)), Some(part(0.4)));
        assert_eq!(answers.get(2, (7, 0.25, 0.4)), Some(part(0.2)));
        assert_eq!(answers.get(2, (9, 0.5, f32::NAN)), Some(part(0.1)));
        assert_eq!(answers.get(2, (7, 0.75, 0.8)), Some(part(0.5)), "a later round");
        assert_eq!(answers.get(2, (7, 0.75, f32::NAN)), None, "another target");
        assert_eq!(answers.get(1, (7, 0.25, 0.4)), None, "another brick");
        assert_eq!(answers.get(5, (2, 0.0, f32::NAN)), None, "a brick never answered");
        assert_eq!(answers.get(2, (8, 0.25, 0.4)), None, "another pixel");
    }

    /// After binary swap the held ranges partition the image, for any rank count and size, and
    /// every exchange is met by the partner's: what one gives, the other keeps, in the same
    /// round.
    #[test]
    fn binary_swap_plans_partition_the_image_and_pair_up() {
        for n in 1..=13 {
            for px in [0, 1, 7, 1000, 1920 * 1080] {
                let plans: Vec<_> = (0..n).map(|r| swap_plan(r, n, px)).collect();
                let mut covered = vec![0u8; px];
                for (_, held) in &plans {
                    held.clone().for_each(|i| covered[i] += 1);
                }
                assert!(covered.iter().all(|&c| c == 1), "{n} ranks, {px} pixels");
                let p = swap_ranks(n);
                assert!(p <= n && 2 * p > n);
                // A rank's rounds: its steps after taking in an extra rank's pixels.
                let rounds =
                    |r: usize| -> Vec<&SwapStep> { plans[r].0.iter().filter(|st| r < p && st.partner < p).collect() };
                for (r, (steps, held)) in plans.iter().enumerate() {
                    assert!(r < p || held.is_empty(), "{n}: extra rank {r} holds pixels");
                    assert!(r >= p || px < p || !held.is_empty(), "{n}: rank {r} holds none");
                    for st in steps {
                        let back = plans[st.partner].0.iter().find(|b| b.partner == r);
                        let back =
                            back.unwrap_or_else(|| panic!("{n}: rank {r}'s partner {} has no step back", st.partner));
                        assert_eq!((&back.keep, &back.give), (&st.give, &st.keep), "{n}: rank {r}");
                    }
                    for (k, st) in rounds(r).iter().enumerate() {
                        assert_eq!(rounds(st.partner)[k].partner, r, "{n}: rank {r} round {k}");
                    }
                }
            }
        }
    }

    /// The `n` records [`encode_sparse`] made, or `None` when `f` is not such an encoding.
    fn decode_sparse<T: WireRecord>(f: &[f32], n: usize) -> Option<Vec<T>> {
        Sparse::from_wire(f.to_vec(), n).map(|v| v.iter().collect())
    }

    /// Sparse records survive the wire, empty, hit-only and full, at lengths off the 16-pixel
    /// words; a message of the wrong length or with a bad state is refused.
    #[test]
    fn sparse_records_round_trip_and_refuse_bad_messages() {
        let full = Partial {
            hit: true,
            rgba: [0.1, 0.2, 0.3, 0.4],
            samples: 9,
            entry: Some((1.5, 0.2)),
            ..Default::default()
        };
        // Equal to neither empty record: it travels whole.
        let odd = Partial { hit: false, samples: 1, ..Default::default() };
        for n in [0, 1, 15, 16, 17, 100] {
            let v: Vec<Partial> = (0..n).map(|i| [Partial::default(), Partial::common(), full, odd][i % 4]).collect();
            let wire = encode_sparse(&v);
            let fulls = v.iter().filter(|p| **p == full || **p == odd).count();
            assert_eq!(wire.len(), n.div_ceil(16) + fulls * PARTIAL_FLOATS, "{n}");
            assert_eq!(decode_sparse::<Partial>(&wire, n).as_deref(), Some(&v[..]), "{n}");
            if fulls > 0 {
                assert!(decode_sparse::<Partial>(&wire[..wire.len() - 1], n).is_none(), "{n}: short");
            }
            let mut long = wire.clone();
            long.push(0.0);
            assert!(decode_sparse::<Partial>(&long, n).is_none(), "{n}: long");
        }
        let bad = [f32::from_bits(3)];
        assert!(decode_sparse::<Partial>(&bad, 1).is_none(), "state 3");
        // A state past the last pixel is not read, as decoding never reads it.
        assert_eq!(decode_sparse::<Partial>(&[f32::from_bits(3 << 2)], 1), Some(vec![Partial::default()]));
        // Read in place, and kept dense.
        let v: Vec<Partial> =
            (0..37).map(|i| [full, Partial::default(), odd, Partial::common(), full][i % 5]).collect();
        let sparse = Sparse::from_wire(encode_sparse(&v), v.len()).unwrap();
        let dense = Sparse::dense(v.clone());
        for (i, p) in v.iter().enumerate() {
            assert_eq!((sparse.get(i), dense.get(i)), (*p, *p), "{i}");
        }
        assert_eq!(sparse.len(), 37);
        let p = Piece { hit: true, alpha: 0.5, samples: 3, ..Default::default() };
        let v = vec![p, Piece::default(), Piece::common()];
        assert_eq!(decode_sparse::<Piece>(&encode_sparse(&v), 3), Some(v));
    }

    /// A piece survives the wire, absent values and places included.
    #[test]
    fn pieces_round_trip_through_floats() {
        let p = Piece {
            hit: true,
            color: [0.1, 0.2, 0.3],
            alpha: 0.9,
            normal: [0.0, -1.0, 0.5],
            entry: Some((3, 1.5, 0.25)),
            exit: None,
            peak: Some((0, 0.5, 2.0)),
            gradient: None,
            crossed: Some(1.75),
            samples: 77,
        };
        let mut wire = vec![];
        p.encode(&mut wire);
        Piece::default().encode(&mut wire);
        assert_eq!(wire.len(), 2 * PIECE_FLOATS);
        assert_eq!(Piece::decode(&wire[..PIECE_FLOATS]), p);
        assert_eq!(Piece::decode(&wire[PIECE_FLOATS..]), Piece::default());
    }
}
