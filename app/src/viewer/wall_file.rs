//! The `wall.toml` schema and its checks, apart from the rest of the powerwall mode so the
//! fuzz target (`tests/fuzz`) can include it as it is.

use anyhow::{bail, Context, Result};
use glam::{DMat4, DVec3};
use reprojection::camera::Screen;
use serde::Deserialize;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Output {
    /// Left and right on alternating vsyncs (shutter glasses), left first.
    FrameSequential,
    SideBySide,
    TopBottom,
}

/// A checked wall configuration.
#[derive(Clone, Debug)]
pub struct WallSpec {
    pub screen: Screen,
    pub eye_separation: f64,
    pub output: Output,
    /// Volume object space → tracker space.
    pub model: DMat4,
    pub tracker: String,
    pub body: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WallFile {
    screen: ScreenFile,
    #[serde(default)]
    stereo: StereoFile,
    #[serde(default)]
    volume: VolumeFile,
    #[serde(default)]
    tracker: TrackerFile,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ScreenFile {
    lower_left: [f64; 3],
    lower_right: [f64; 3],
    upper_left: [f64; 3],
    resolution: [u32; 2],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields, default)]
struct StereoFile {
    eye_separation: f64,
    output: String,
}

impl Default for StereoFile {
    fn default() -> Self {
        Self { eye_separation: 0.064, output: "frame-sequential".into() }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields, default)]
struct VolumeFile {
    center: [f64; 3],
    size: f64,
}

impl Default for VolumeFile {
    fn default() -> Self {
        Self { center: [0.0, 1.2, -0.4], size: 1.0 }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields, default)]
struct TrackerFile {
    source: String,
    body: u32,
}

impl Default for TrackerFile {
    fn default() -> Self {
        Self { source: "builtin:walk".into(), body: 0 }
    }
}

pub fn parse(text: &str, name: &str) -> Result<WallSpec> {
    let f: WallFile = toml::from_str(text).with_context(|| format!("{name}: bad wall configuration"))?;
    let v = |a: [f64; 3]| DVec3::from_array(a);
    let (ll, lr, ul) = (v(f.screen.lower_left), v(f.screen.lower_right), v(f.screen.upper_left));
    let (right, up) = (lr - ll, ul - ll);
    let [w, h] = f.screen.resolution;
    if !(ll.is_finite() && lr.is_finite() && ul.is_finite()) || right.length() < 1e-6 || up.length() < 1e-6 {
        bail!("{name}: the screen corners must be finite and distinct");
    }
    if right.normalize().dot(up.normalize()).abs() > 1e-3 {
        bail!("{name}: the screen's edges must be at right angles (lower_left→lower_right ⟂ lower_left→upper_left)");
    }
    if !(16..=16384).contains(&w) || !(16..=16384).contains(&h) {
        bail!("{name}: resolution {w}x{h} must be 16..=16384 on each side");
    }
    if !(0.0..=0.2).contains(&f.stereo.eye_separation) {
        bail!("{name}: eye_separation {} m must be in [0, 0.2]", f.stereo.eye_separation);
    }
    let output = match f.stereo.output.as_str() {
        "frame-sequential" => Output::FrameSequential,
        "side-by-side" => Output::SideBySide,
        "top-bottom" => Output::TopBottom,
        o => bail!("{name}: output '{o}' must be frame-sequential, side-by-side or top-bottom"),
    };
    if !(f.volume.size > 0.0 && f.volume.size.is_finite()) {
        bail!("{name}: volume size must be positive");
    }
    let model = DMat4::from_translation(v(f.volume.center)) * DMat4::from_scale(DVec3::splat(f.volume.size));
    Ok(WallSpec {
        screen: Screen { lower_left: ll, lower_right: lr, upper_left: ul, width: w, height: h },
        eye_separation: f.stereo.eye_separation,
        output,
        model,
        tracker: f.tracker.source,
        body: f.tracker.body,
    })
}
