//! The display never misses a vsync to keep quality: it gives up quality. The governor watches
//! the core's own work per vsync against a budget and steps down a ladder (two-frame filling
//! first, where it is on, then mesh → points → half, then quarter internal resolution,
//! upscaled at present) when the cost nears it, and back up when there is room.

use reprojection::reproject::Method;
use serde::Serialize;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Level {
    pub method: Method,
    /// Internal resolution divisor: 1, 2 or 4.
    pub scale: u32,
    /// Two-frame hole filling (the ladder's top rung, where the display asked for it).
    pub fill: bool,
}

impl Level {
    pub fn name(self) -> &'static str {
        match (self.method, self.scale, self.fill) {
            (Method::Mesh, _, true) => "mesh+fill",
            (Method::Points, _, true) => "points+fill",
            _ => self.plain_name(),
        }
    }

    fn plain_name(self) -> &'static str {
        match (self.method, self.scale) {
            (Method::Mesh, 1) => "mesh",
            (Method::Points, 1) => "points",
            (Method::Mesh, 2) => "mesh/2",
            (Method::Points, 2) => "points/2",
            (Method::Mesh, _) => "mesh/4",
            (Method::Points, _) => "points/4",
        }
    }
}

/// One change of level.
#[derive(Clone, Debug, Serialize)]
pub struct QualityStep {
    pub vsync: u64,
    pub from: &'static str,
    pub to: &'static str,
    /// The smoothed cost per vsync that caused it, ms.
    pub cost_ms: f64,
}

pub struct Governor {
    ladder: Vec<Level>,
    at: usize,
    /// Work allowed per vsync, ms.
    pub budget_ms: f64,
    enabled: bool,
    cost: Option<f64>,
    /// Vsyncs in a row with room to step up, and how many are needed (doubles after a failed
    /// step up, so the level does not flap).
    calm: u32,
    calm_needed: u32,
    /// Vsyncs in a row over the budget.
    over: u32,
    /// The smoothed cost last seen at each level.
    known: Vec<Option<f64>>,
    pub steps: Vec<QualityStep>,
    /// Vsyncs with work still to ignore: the first ones make the display's buffers.
    warmup: u32,
}

/// Step down above this share of the budget; step up when the level above was last seen below
/// `UP`, or never.
const DOWN: f64 = 0.8;
/// What one step down is taken to leave of the cost (measured here: mesh → points ≈ 0.6,
/// each halving of the resolution ≈ 0.3; the larger, so a jump never goes too far).
const CUT: f64 = 0.6;
const UP: f64 = 0.6;
/// The first vsyncs that warp allocate the z-buffer, scratch rows and source copies; their cost
/// says little about the steady state, so it is not remembered against the level.
const WARMUP: u32 = 3;

impl Governor {
    /// `method`: the best level wanted; `period_ms`: the vsync period; `enabled`: adapt at all.
    pub fn new(method: Method, period_ms: f64, enabled: bool) -> Self {
        let mut ladder = vec![];
        for scale in [1, 2, 4] {
            if method == Method::Mesh && scale == 1 {
                ladder.push(Level { method: Method::Mesh, scale, fill: false });
            }
            ladder.push(Level { method: Method::Points, scale, fill: false });
        }
        let n = ladder.len();
        // Present and the rest of the vsync need the remainder.
        Self {
            ladder,
            at: 0,
            budget_ms: 0.7 * period_ms,
            enabled,
            cost: None,
            calm: 0,
            calm_needed: 90,
            over: 0,
            known: vec![None; n],
            steps: Vec::new(),
            warmup: WARMUP,
        }
    }

    pub fn level(&self) -> Level {
        self.ladder[self.at]
    }

    /// Puts two-frame filling on top of the ladder: the first quality given up, as it costs a
    /// second warp and buys the fewest dB (README, the lever ablation). Starts there.
    pub fn offer_fill(&mut self) {
        if self.ladder[0].fill {
            return;
        }
        self.ladder.insert(0, Level { fill: true, ..self.ladder[0] });
        self.known.insert(0, None);
        self.at = 0;
    }

    /// Records one vsync's work; may change the level for the next.
    pub fn observe(&mut self, vsync: u64, work_ms: f64) {
        if !self.enabled || !work_ms.is_finite() {
            return;
        }
        let c = self.cost.map_or(work_ms, |c| 0.75 * c + 0.25 * work_ms);
        self.cost = Some(c);
        // A warm-up vsync may step down (the vsync comes first) but does not brand the level
        // too dear: it is retried after the usual calm spell.
        if self.warmup > 0 {
            self.warmup -= 1;
        } else {
            self.known[self.at] = Some(c);
        }
        // Two vsyncs in a row over the whole budget step down at once: a single one is a stall
        // (the scheduler, a page fault) that a lower level would not have avoided.
        self.over = if work_ms > self.budget_ms { self.over + 1 } else { 0 };
        if (c > DOWN * self.budget_ms || self.over >= 2) && self.at + 1 < self.ladder.len() {
            // As far down as the cost predicts it takes (each step down cuts the cost by about
            // `CUT`: mesh → points drops the triangles, halving the resolution quarters the
            // pixels), so a start far over budget misses one vsync, not one per level.
            let (mut to, mut est) = (self.at + 1, c * CUT);
            while est > DOWN * self.budget_ms && to + 1 < self.ladder.len() {
                (to, est) = (to + 1, est * CUT);
            }
            self.change(vsync, to, c);
            // Stepping down soon after stepping up: the level above does not fit; wait longer.
            self.calm_needed = (self.calm_needed * 2).min(90 * 16);
            return;
        }
        self.calm = if self.at > 0 && c < 0.5 * self.budget_ms { self.calm + 1 } else { 0 };
        // A level above last seen too dear is tried again, but only after four times as long:
        // a stall once (a page fault, a burst of load) must not lower quality for good.
        let above_fits = self.at > 0 && self.known[self.at - 1].is_none_or(|k| k < UP * self.budget_ms);
        let need = if above_fits { self.calm_needed } else { 4 * self.calm_needed };
        if self.at > 0 && self.calm >= need {
            self.change(vsync, self.at - 1, c);
        }
    }

    fn change(&mut self, vsync: u64, to: usize, cost_ms: f64) {
        let from = self.ladder[self.at].name();
        self.at = to;
        self.calm = 0;
        self.over = 0;
        // The new level's cost is unknown until measured.
        self.cost = None;
        self.steps.push(QualityStep { vsync, from, to: self.ladder[to].name(), cost_ms });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A governor (10 ms vsyncs) past cheap warm-up vsyncs.
    fn warm(method: Method) -> Governor {
        let mut g = Governor::new(method, 10.0, true);
        let start = g.level();
        for k in 0..WARMUP {
            g.observe(k as u64, 1.0);
        }
        assert_eq!(g.level(), start);
        // The cases below start from an unmeasured cost, as a fresh level does.
        g.cost = None;
        g
    }

    /// A first vsync that allocates steps down at once (the vsync comes first), but the level
    /// is tried again after the usual calm spell, not the four-times-longer one of a level
    /// measured too dear.
    #[test]
    fn a_costly_first_vsync_steps_down_but_is_not_held_against_the_level() {
        let mut g = Governor::new(Method::Mesh, 10.0, true);
        g.observe(0, 30.0);
        assert_ne!(g.level().name(), "mesh");
        let mut k = 1;
        while g.level().name() != "mesh" && k < 2000 {
            g.observe(k, 1.0);
            k += 1;
        }
        assert_eq!(g.level().name(), "mesh", "{:?}", g.steps);
        assert!(k < 4 * 180, "back to the mesh after {k} vsyncs");
    }

    /// With filling offered, it is the first thing given up: a cost a little over the budget
    /// steps to the mesh alone, and room brings it back.
    #[test]
    fn filling_is_given_up_first() {
        let mut g = warm(Method::Mesh);
        g.offer_fill();
        g.offer_fill();
        assert_eq!(g.level().name(), "mesh+fill");
        g.observe(0, 7.0); // over 0.8 × 7 ms; 0.6 × 7 fits
        assert_eq!((g.level().name(), g.level().fill), ("mesh", false));
        for k in 1..1000 {
            g.observe(k, 1.0);
        }
        assert_eq!(g.level().name(), "mesh+fill", "{:?}", g.steps);
    }

    #[test]
    fn steps_down_when_over_budget_and_back_up_with_room() {
        let mut g = warm(Method::Mesh);
        assert_eq!(g.level().name(), "mesh");
        g.observe(0, 9.0); // the first vsync sets the cost: over 0.8 × 7 ms, 0.6 × 9 fits
        assert_eq!(g.level().name(), "points");
        g.observe(1, 6.5);
        assert_eq!(g.level().name(), "points/2");
        g.observe(2, 1.0);
        g.observe(3, 9.0); // one stall: smoothed 3.0, no step
        g.observe(4, 1.0);
        assert_eq!(g.level().name(), "points/2");
        // Cheap now, but points was measured too dear: it waits 4 × 360 vsyncs before a retry.
        for k in 5..1000 {
            g.observe(k, 1.0);
        }
        assert_eq!(g.level().name(), "points/2", "{:?}", g.steps);
        for k in 1000..1500 {
            g.observe(k, 1.0);
        }
        assert_eq!(g.level().name(), "points", "{:?}", g.steps);
        // Off: the level never changes.
        // Far over budget: one jump to the level predicted to fit (22 × 0.6³ = 4.8 < 5.6).
        let mut far = warm(Method::Mesh);
        far.observe(0, 22.0);
        assert_eq!((far.level().name(), far.steps.len()), ("points/4", 1));
        let mut off = Governor::new(Method::Mesh, 10.0, false);
        off.observe(0, 100.0);
        assert_eq!(off.level().name(), "mesh");
    }

    #[test]
    fn a_single_stall_does_not_lower_quality_for_good() {
        let mut g = warm(Method::Points);
        g.observe(0, 1.0);
        g.observe(1, 20.0); // smoothed 5.75: over 0.8 × 7 ms
        assert_eq!(g.level().name(), "points/2");
        for k in 2..2000 {
            g.observe(k, 1.0);
        }
        assert_eq!(g.level().name(), "points", "{:?}", g.steps);
        assert_eq!(g.steps.len(), 2);
    }
}
