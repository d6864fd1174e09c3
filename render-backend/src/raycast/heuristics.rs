//! The depth heuristics of thesis 6.2.3 as a per-ray state machine that sees every sample once.
//! The two-pass heuristics get their target opacity from it and find the crossing in a second
//! march over the same samples.
//!
//! "Non-transparent" is literal: step-corrected opacity above zero. So every threshold crossing
//! lies between entry and exit by construction.

use reprojection::DepthHeuristic;

#[derive(Clone, Copy, Debug)]
pub struct DepthTracker {
    threshold: f32,
    entry: Option<(f32, f32)>,
    exit: Option<f32>,
    peak: Option<(f32, f32)>,
    gradient: Option<(f32, f32)>,
    prev_alpha: f32,
    crossed: Option<f32>,
}

impl DepthTracker {
    pub fn new(threshold: f32) -> Self {
        Self { threshold, entry: None, exit: None, peak: None, gradient: None, prev_alpha: 0.0, crossed: None }
    }

    /// A tracker for the part of a ray after a sample of opacity `prev_alpha` (a brick's part:
    /// its first gradient is against that sample, as on the whole ray).
    pub fn after(threshold: f32, prev_alpha: f32) -> Self {
        Self { prev_alpha, ..Self::new(threshold) }
    }

    /// The first non-transparent sample: (t, accumulated opacity after it).
    pub fn entry(&self) -> Option<(f32, f32)> {
        self.entry
    }

    /// The last non-transparent sample's t.
    pub fn exit(&self) -> Option<f32> {
        self.exit
    }

    /// The most opaque sample: (opacity, t), the first of equals.
    pub fn peak(&self) -> Option<(f32, f32)> {
        self.peak
    }

    /// The largest opacity change between neighbouring samples: (change, t), the first of equals.
    pub fn gradient(&self) -> Option<(f32, f32)> {
        self.gradient
    }

    /// Where the accumulated opacity first reached the threshold.
    pub fn crossed(&self) -> Option<f32> {
        self.crossed
    }

    /// One sample at ray parameter `t`, of step-corrected opacity `alpha`, after which the ray's
    /// accumulated opacity is `acc`.
    #[inline]
    pub fn push(&mut self, t: f32, alpha: f32, acc: f32) {
        if alpha > 0.0 {
            if self.entry.is_none() {
                self.entry = Some((t, acc));
            }
            self.exit = Some(t);
        }
        if alpha > 0.0 && self.peak.is_none_or(|(a, _)| alpha > a) {
            self.peak = Some((alpha, t));
        }
        let g = (alpha - self.prev_alpha).abs();
        if g > 0.0 && self.gradient.is_none_or(|(v, _)| g > v) {
            self.gradient = Some((g, t));
        }
        self.prev_alpha = alpha;
        if self.crossed.is_none() && acc >= self.threshold {
            self.crossed = Some(t);
        }
    }

    /// The depth point of a one-pass heuristic; `threshold` falls back to exit when the ray never
    /// reaches it.
    pub fn one_pass(&self, h: DepthHeuristic) -> Option<f32> {
        match h {
            DepthHeuristic::Entry => self.entry.map(|e| e.0),
            DepthHeuristic::Exit => self.exit,
            DepthHeuristic::Midpoint => Some((self.entry?.0 + self.exit?) * 0.5),
            DepthHeuristic::Peak => self.peak.map(|p| p.1),
            DepthHeuristic::Threshold => self.crossed.or(self.exit),
            DepthHeuristic::Gradient => self.gradient.map(|(_, t)| t),
            DepthHeuristic::RelativeThreshold | DepthHeuristic::EntryExitMean => None,
        }
    }
}

/// The opacity a threshold heuristic's depth point is where the ray first reaches: the level
/// `threshold`, `relative` · the ray's opacity `total`, or the mean of the entry's opacity and
/// `total`; None for the other heuristics. The SIMD kernel's `Scene::target` computes the same float operations: keep in sync.
pub fn target_opacity(
    h: DepthHeuristic,
    threshold: f32,
    relative: f32,
    entry_acc: Option<f32>,
    total: f32,
) -> Option<f32> {
    match h {
        DepthHeuristic::Threshold => Some(threshold),
        DepthHeuristic::RelativeThreshold => Some(relative * total),
        DepthHeuristic::EntryExitMean => Some((entry_acc.unwrap_or(0.0) + total) * 0.5),
        _ => None,
    }
}
