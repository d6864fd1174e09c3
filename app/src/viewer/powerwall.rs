//! The active-stereo powerwall (thesis 6.4): a screen fixed in tracker space, a tracked head,
//! and per eye the generalized off-axis projection from the screen corners. Both eyes are only
//! ever shown from 2.5D frames of the same timestamp.
//!
//! `wall.toml`:
//! ```toml
//! [screen]            # metres, tracker space
//! lower_left = [-1.5, 0.0, 0.0]
//! lower_right = [1.5, 0.0, 0.0]
//! upper_left = [-1.5, 2.0, 0.0]
//! resolution = [1920, 1080]
//! [stereo]
//! eye_separation = 0.064
//! output = "frame-sequential"   # or "side-by-side", "top-bottom"
//! [volume]
//! center = [0.0, 1.2, -0.4]
//! size = 1.0                    # metres along the volume's longest side
//! [tracker]
//! source = "builtin:walk"       # or "udp:127.0.0.1:5000" (ART DTrack ASCII)
//! body = 0
//! ```

use super::core::Layout;
use super::tracker::{Flystick, Pose, UdpTracker};
use anyhow::{bail, Context, Result};
use glam::{DMat3, DVec3};
use reprojection::camera::{eye_positions, Screen};
use reprojection::{Camera, Viewport};
use std::path::Path;

pub use super::wall_file::Output;

impl Output {
    pub fn name(self) -> &'static str {
        self.layout().name()
    }

    pub fn layout(self) -> Layout {
        match self {
            Output::FrameSequential => Layout::FrameSequential,
            Output::SideBySide => Layout::SideBySide,
            Output::TopBottom => Layout::TopBottom,
        }
    }
}

/// A checked wall configuration (see [`super::wall_file`]).
pub use super::wall_file::WallSpec as Wall;

impl Wall {
    /// A 3 m × 2 m wall standing on the floor at z = 0.
    pub fn default_wall() -> Self {
        Self::from_text("[screen]\nlower_left = [-1.5, 0.0, 0.0]\nlower_right = [1.5, 0.0, 0.0]\nupper_left = [-1.5, 2.0, 0.0]\nresolution = [1920, 1280]\n", "built-in wall")
            .expect("the built-in wall is valid")
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        Self::from_text(&text, &path.display().to_string())
    }

    fn from_text(text: &str, name: &str) -> Result<Self> {
        let w = super::wall_file::parse(text, name)?;
        Ok(Self {
            screen: w.screen,
            eye_separation: w.eye_separation,
            output: w.output,
            model: w.model,
            tracker: w.tracker,
            body: w.body,
        })
    }

    /// Both eyes' cameras for a head pose, each `viewport` large.
    pub fn eyes(&self, head: &Pose, viewport: Viewport) -> [Camera; 2] {
        let (l, r) = eye_positions(head.position, head.rotation * DVec3::X, self.eye_separation);
        [self.eye_camera(l, viewport), self.eye_camera(r, viewport)]
    }

    /// The off-axis camera of an eye at `eye` (tracker space): view and projection both follow
    /// the eye, so points on the screen plane keep their pixel.
    pub fn eye_camera(&self, eye: DVec3, viewport: Viewport) -> Camera {
        let s = Screen { width: viewport.width(), height: viewport.height(), ..self.screen };
        s.camera(eye, self.model, 0.05, 50.0)
    }

    /// The request camera for a predicted eye pose (in the volume's object space, as a view
    /// matrix gives it): rebuilt off-axis from the predicted eye's position.
    pub fn predicted_camera(&self, current: &Camera, pose: reprojection::predict::RigidPose) -> Camera {
        self.eye_camera(self.model.transform_point3(pose.position), current.viewport)
    }
}

/// A viewer walking in front of the wall, looking around a little.
pub fn walk(t: f64) -> Pose {
    Pose {
        position: DVec3::new(0.5 * (0.4 * t).sin(), 1.65 + 0.03 * (1.1 * t).sin(), 2.2 + 0.3 * (0.25 * t).sin()),
        rotation: DMat3::from_rotation_y(0.2 * (0.5 * t).sin()),
    }
}

/// Where head poses come from.
pub enum Head {
    Walk,
    Udp(UdpTracker),
    /// A recorded trace: (seconds, pose), sorted by time, and the Flystick states in it.
    Trace(Vec<(f64, Pose)>, Vec<(f64, Flystick)>),
}

/// Reads a recorded DTrack trace: one `SECONDS 6d …` line per sample (other lines, blank lines
/// and `#` comments are ignored; a malformed 6d line is logged and skipped).
pub fn load_trace(path: &Path, body: u32) -> Result<Vec<(f64, Pose)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read trace {}", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let Some((t, rest)) = line.split_once(char::is_whitespace) else { continue };
        let Ok(t) = t.parse::<f64>() else {
            tracing::warn!("{}:{}: skipping a line without a time stamp", path.display(), n + 1);
            continue;
        };
        if let Some(p) = super::tracker::body_in_datagram(rest, body).filter(|_| t.is_finite()) {
            out.push((t, p));
        }
    }
    anyhow::ensure!(!out.is_empty(), "trace {} holds no pose of body {body}", path.display());
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

/// The `SECONDS 6df2 …` samples of Flystick `id` in a trace, sorted by time (none is fine).
pub fn load_flystick_trace(path: &Path, id: u32) -> Result<Vec<(f64, Flystick)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read trace {}", path.display()))?;
    let mut out: Vec<(f64, Flystick)> = text
        .lines()
        .filter_map(|l| {
            let (t, rest) = l.trim().split_once(char::is_whitespace)?;
            let t = t.parse::<f64>().ok().filter(|t| t.is_finite())?;
            Some((t, super::tracker::flystick_in_datagram(rest, id)?))
        })
        .collect();
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

/// The newest sample at or before `t` of a trace replayed in a loop of `span` seconds from `t0`.
fn replayed<T: Copy>(samples: &[(f64, T)], t0: f64, span: f64, t: f64) -> Option<T> {
    let t = t0 + if span > 0.0 { t.rem_euclid(span) } else { 0.0 };
    let i = samples.partition_point(|s| s.0 <= t).checked_sub(1)?;
    Some(samples[i].1)
}

impl Head {
    pub fn from_source(src: &str, body: u32) -> Result<Self> {
        if let Some(file) =
            src.strip_prefix("file:").or_else(|| (src.ends_with(".trace") || src.ends_with(".txt")).then_some(src))
        {
            let path = Path::new(file);
            return Ok(Head::Trace(load_trace(path, body)?, load_flystick_trace(path, 0)?));
        }
        match src.strip_prefix("udp:") {
            Some(addr) => {
                let t = UdpTracker::bind(addr, body).with_context(|| format!("tracker {src}"))?;
                tracing::info!("listening for DTrack 6d body {body} on UDP port {}", t.port);
                Ok(Head::Udp(t))
            }
            None if src == "builtin:walk" => Ok(Head::Walk),
            None => bail!("tracker source '{src}' must be builtin:walk, udp:ADDR:PORT or a trace file (file:PATH)"),
        }
    }

    pub fn pose(&self, t: f64) -> Pose {
        match self {
            Head::Walk => walk(t),
            // Until the first datagram: a viewer standing 2 m in front of the wall's centre.
            Head::Udp(u) => {
                u.pose().unwrap_or(Pose { position: DVec3::new(0.0, 1.65, 2.0), rotation: DMat3::IDENTITY })
            }
            // The newest sample at or before t, replayed in a loop.
            Head::Trace(samples, _) => {
                let span = samples.last().map_or(0.0, |s| s.0) - samples[0].0;
                replayed(samples, samples[0].0, span, t).unwrap_or(samples[0].1)
            }
        }
    }

    /// Flystick 0 at `t`: from the tracker, or the trace (on the head's loop); `None` where
    /// there is none.
    pub fn flystick(&self, t: f64) -> Option<Flystick> {
        match self {
            Head::Walk => None,
            Head::Udp(u) => u.flystick(0),
            Head::Trace(head, sticks) => {
                let span = head.last().map_or(0.0, |s| s.0) - head[0].0;
                replayed(sticks, head[0].0, span, t)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use reprojection::predict::RigidPose;

    #[test]
    fn a_predicted_wall_camera_is_the_wall_camera_at_that_eye() {
        let wall = Wall::default_wall();
        let vp = Viewport::new(64, 48);
        let (now, later) = (wall.eyes(&walk(1.0), vp), wall.eyes(&walk(1.2), vp));
        for e in 0..2 {
            let got = wall.predicted_camera(&now[e], RigidPose::of_view(&later[e].view));
            assert!(got.view.abs_diff_eq(later[e].view, 1e-9) && got.proj.abs_diff_eq(later[e].proj, 1e-9));
        }
    }

    #[test]
    fn wall_views_round_trip_through_poses() {
        let wall = Wall::default_wall();
        for t in [0.0, 1.0, 2.5] {
            for c in wall.eyes(&walk(t), Viewport::new(64, 48)) {
                let back = RigidPose::of_view(&c.view).view_like(&c.view);
                assert!(back.abs_diff_eq(c.view, 1e-9), "{:?}\n{:?}", c.view, back);
            }
        }
    }
}
