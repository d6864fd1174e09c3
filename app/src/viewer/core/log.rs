//! The per-vsync frame log (`frames.jsonl`) and the statistics derived from it. The report's
//! counts come from these records and nothing else, so they can be checked from outside.

use super::session::EyeSource;
use crate::output::percentile;
use serde::Serialize;
use std::io::Write;
use std::path::Path;

/// Which eye(s) a vsync put on screen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Shown {
    Mono,
    Left,
    Right,
    Both,
}

/// One vsync. `left` carries the mono eye.
#[derive(Clone, Debug, Serialize)]
pub struct FrameRecord {
    pub vsync: u64,
    pub t_ms: f64,
    pub shown: Shown,
    /// The work of an earlier vsync overran this one: its image is shown again.
    pub missed: bool,
    pub left: Option<EyeSource>,
    pub right: Option<EyeSource>,
    /// The frames shown are at most one request older than the newest delivered.
    pub fresh: bool,
    /// Display time minus each shown eye's source timestamp, ms.
    pub age_ms: Vec<f64>,
    /// The quality level in force (see `governor`).
    pub level: &'static str,
    /// The rotation the warp made for the first eye shown: its frame's pose to the eye's now.
    pub warp_deg: Option<f64>,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct P3 {
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
}

impl P3 {
    pub fn of(xs: &[f64]) -> Self {
        let mut v = xs.to_vec();
        Self { p50: percentile(&mut v, 0.5), p95: percentile(&mut v, 0.95), p99: percentile(&mut v, 0.99) }
    }
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct P2 {
    pub p50: f64,
    pub p95: f64,
}

impl P2 {
    pub fn of(xs: &[f64]) -> Self {
        let mut v = xs.to_vec();
        Self { p50: percentile(&mut v, 0.5), p95: percentile(&mut v, 0.95) }
    }
}

/// What pose prediction did (see `reprojection::predict`).
#[derive(Clone, Debug, Serialize)]
pub struct PredictionReport {
    /// off, auto, or the fixed horizon in ms.
    pub predict: String,
    pub horizon_ms: P2,
    /// Predicted against the pose seen at the target time.
    pub error_deg: P2,
    pub error_mm: P2,
    /// The same horizon's motion: what the warp would have had to cover without prediction.
    pub unpredicted_deg: P2,
    pub scored: usize,
}

impl PredictionReport {
    pub fn of(predict: &reprojection::predict::Horizon, s: &super::PredictionStats) -> Self {
        use reprojection::predict::Horizon;
        Self {
            predict: match predict {
                Horizon::Off => "off".into(),
                Horizon::Auto => "auto".into(),
                Horizon::Ms(ms) => format!("{ms}"),
            },
            horizon_ms: P2::of(&s.horizon_ms),
            error_deg: P2::of(&s.error_deg),
            error_mm: P2::of(&s.error_mm),
            unpredicted_deg: P2::of(&s.unpredicted_deg),
            scored: s.error_deg.len(),
        }
    }
}

/// The other latency-hiding levers: the guard band, two-frame filling and where lighting is.
#[derive(Clone, Debug, Serialize)]
pub struct LeverReport {
    /// auto, or the fixed margin in degrees.
    pub guard_band: String,
    /// The margin each request was widened by, degrees.
    pub guard_band_deg: P2,
    pub fill: &'static str,
    /// Share of shown vsyncs that warped a fill frame, and its parallax to the newest (°).
    pub fill_fraction: f64,
    pub fill_parallax_deg: P2,
    pub lighting: &'static str,
    /// Whether the mesh kept quads that continue their neighbours' slope (`--mesh-slopes`).
    pub mesh_slopes: bool,
    /// How many times denser per side than the display frames were asked for (`--frame-scale`).
    pub frame_scale: f64,
}

/// Stereo facts, all from the records.
#[derive(Clone, Debug, Serialize)]
pub struct StereoStats {
    /// Share of stereo vsyncs that showed a matched pair at most one request old.
    pub matched_fraction: f64,
    /// Vsyncs whose two eyes came from different instants. Must be 0.
    pub mismatches: u64,
    /// The same count under its earlier name.
    pub eye_timestamp_mismatches: u64,
    /// Vsyncs that showed a matched pair more than one request old.
    pub stale_pairs_shown: u64,
    /// Frame-sequential vsyncs (not missed) whose eye is not vsync % 2 (left on even). Must be 0.
    pub eye_order_violations: u64,
    pub eye_order: &'static str,
    pub frame_age_ms_left: P3,
    pub frame_age_ms_right: P3,
}

#[derive(Default)]
pub struct FrameLog {
    pub records: Vec<FrameRecord>,
}

impl FrameLog {
    pub fn push(&mut self, r: FrameRecord) {
        self.records.push(r);
    }

    pub fn displayed(&self) -> usize {
        self.records.iter().filter(|r| !r.missed && r.left.is_some()).count()
    }

    pub fn missed(&self) -> usize {
        self.records.iter().filter(|r| r.missed).count()
    }

    /// A time-varying volume's playback as shown (`None` for a static one).
    pub fn time_steps(&self) -> Option<TimeStepReport> {
        let shown: Vec<&FrameRecord> = self.records.iter().filter(|r| !r.missed && r.left.is_some()).collect();
        if !shown.iter().any(|r| r.left.and_then(|s| s.step).is_some()) {
            return None;
        }
        let step = |r: &FrameRecord| r.left.and_then(|s| s.step);
        // Runs of one step: how many vsyncs showed each step before the next.
        let mut runs = vec![];
        let mut distinct = std::collections::BTreeSet::new();
        for r in &shown {
            distinct.insert(step(r));
            match runs.last_mut() {
                Some((s, n)) if *s == step(r) => *n += 1,
                _ => runs.push((step(r), 1usize)),
            }
        }
        let per_step: Vec<f64> = runs.iter().map(|&(_, n)| n as f64).collect();
        Some(TimeStepReport {
            steps_shown: distinct.len(),
            step_changes: runs.len().saturating_sub(1),
            vsyncs_per_step: P3::of(&per_step),
            mixed_vsyncs: shown
                .iter()
                .filter(|r| r.right.is_some_and(|s| Some(s.step) != r.left.map(|l| l.step)))
                .count(),
        })
    }

    pub fn warp_deg(&self) -> Vec<f64> {
        self.records.iter().filter(|r| !r.missed).filter_map(|r| r.warp_deg).collect()
    }

    pub fn ages(&self) -> Vec<f64> {
        self.records.iter().filter(|r| !r.missed).flat_map(|r| r.age_ms.iter().copied()).collect()
    }

    /// Writes one JSON object per vsync.
    pub fn write_jsonl(&self, path: &Path) -> anyhow::Result<()> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
        for r in &self.records {
            serde_json::to_writer(&mut f, r)?;
            f.write_all(b"\n")?;
        }
        f.flush()?;
        Ok(())
    }

    pub fn stereo(&self, frame_sequential: bool) -> StereoStats {
        stereo_stats(&self.records, frame_sequential)
    }
}

/// Stereo statistics of a run's records (also used on a `frames.jsonl` read back in tests).
pub fn stereo_stats(records: &[FrameRecord], frame_sequential: bool) -> StereoStats {
    let (mut matched, mut mismatches, mut stale, mut order, mut n) = (0u64, 0u64, 0u64, 0u64, 0u64);
    let (mut al, mut ar) = (Vec::new(), Vec::new());
    for r in records {
        n += 1;
        match (r.left, r.right) {
            (Some(l), Some(rr)) if l == rr => {
                if r.fresh {
                    matched += 1;
                } else {
                    stale += 1;
                }
            }
            (Some(_), Some(_)) => mismatches += 1,
            _ => {}
        }
        if frame_sequential && !r.missed && r.left.is_some() {
            let want = if r.vsync % 2 == 0 { Shown::Left } else { Shown::Right };
            order += (r.shown != want) as u64;
        }
        if !r.missed {
            match r.shown {
                Shown::Left => al.extend(r.age_ms.first()),
                Shown::Right => ar.extend(r.age_ms.first()),
                Shown::Both => {
                    al.extend(r.age_ms.first());
                    ar.extend(r.age_ms.get(1));
                }
                Shown::Mono => {}
            }
        }
    }
    StereoStats {
        matched_fraction: if n > 0 { matched as f64 / n as f64 } else { 0.0 },
        mismatches,
        eye_timestamp_mismatches: mismatches,
        stale_pairs_shown: stale,
        eye_order_violations: order,
        eye_order: if !frame_sequential {
            "both"
        } else if order == 0 {
            "left on even vsyncs"
        } else {
            "violated"
        },
        frame_age_ms_left: P3::of(&al),
        frame_age_ms_right: P3::of(&ar),
    }
}

/// Stereo facts of a run: the frame log's, and the session's.
#[derive(Clone, Debug, Serialize)]
pub struct StereoReport {
    #[serde(flatten)]
    pub stats: StereoStats,
    /// Requests one eye-server delivered that the other never did (two servers).
    pub unmatched_pairs: u64,
    pub output: &'static str,
    pub servers: usize,
    /// Lockstep depth at the end (two servers), in requests.
    pub lockstep_depth: u64,
    /// Requests held back by the lockstep.
    pub requests_held: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct QualityReport {
    pub budget_ms: f64,
    pub work_ms: P3,
    pub final_level: &'static str,
    pub steps: Vec<super::governor::QualityStep>,
}

/// What a time-varying volume's playback showed.
#[derive(Clone, Debug, Serialize)]
pub struct TimeStepReport {
    /// Distinct steps shown.
    pub steps_shown: usize,
    pub step_changes: usize,
    /// Vsyncs each step stayed on screen (runs of one step).
    pub vsyncs_per_step: P3,
    /// Vsyncs whose eyes showed different steps: 0 by design (pairs and lockstep matches carry
    /// one step, and fill frames are of the step shown).
    pub mixed_vsyncs: usize,
}

/// What every display mode reports, from its frame log and its core; each mode's
/// `report.json` flattens it next to its own fields.
#[derive(Clone, Debug, Serialize)]
pub struct DisplayStats {
    pub displayed_frames: usize,
    pub missed_vsyncs: usize,
    pub frame_age_ms: P3,
    /// The rotation each vsync's warp made (frame pose → eye pose), degrees.
    pub warp_deg: P2,
    /// The method at the end, or "none".
    pub reprojection: &'static str,
    pub reproject_on: &'static str,
    pub pairs_received: u64,
    pub pairs_refused: u64,
    /// Vsyncs that found nothing newer matched and showed the last matched frames again.
    pub no_new_match: u64,
    /// Vsyncs whose eye pose had no frustum (a head on a wall's plane): refused, and the last
    /// good frame shown again.
    pub degenerate_poses: u64,
    pub quality: QualityReport,
    pub prediction: PredictionReport,
    pub levers: LeverReport,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stereo: Option<StereoReport>,
    /// A time-varying volume's playback.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_steps: Option<TimeStepReport>,
    /// What a wall's Flystick did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub interaction: Option<super::grab::InteractionReport>,
    pub machine: crate::machine::Machine,
    pub version: &'static str,
}
