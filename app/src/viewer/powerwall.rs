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

use super::tracker::{Pose, UdpTracker};
use super::{HeadlessOptions, VsyncClock};
use crate::machine;
use crate::output::{percentile, write_json, write_rgba_png};
use anyhow::{bail, Context, Result};
use glam::{DMat3, DMat4, DVec3};
use net::client::Client;
use net::slot::{newest_common, FramePair};
use net::wire::{EyeView, RenderRequest};
use reprojection::camera::{eye_positions, Screen};
use reprojection::metrics::{hole_fraction, rectified_psnr};
use reprojection::reproject::Reprojector;
use reprojection::{Camera, DepthHeuristic, Eye, FrameSource, Viewport};
use serde::Deserialize;
use serde_json::json;
use std::collections::HashSet;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Output {
    /// Left and right on alternating vsyncs (shutter glasses), left first.
    FrameSequential,
    SideBySide,
    TopBottom,
}

impl Output {
    pub fn name(self) -> &'static str {
        match self {
            Output::FrameSequential => "frame-sequential",
            Output::SideBySide => "side-by-side",
            Output::TopBottom => "top-bottom",
        }
    }
}

#[derive(Clone, Debug)]
pub struct Wall {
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
        let f: WallFile = toml::from_str(text).with_context(|| format!("{name}: bad wall configuration"))?;
        let v = |a: [f64; 3]| DVec3::from_array(a);
        let (ll, lr, ul) = (v(f.screen.lower_left), v(f.screen.lower_right), v(f.screen.upper_left));
        let (right, up) = (lr - ll, ul - ll);
        let [w, h] = f.screen.resolution;
        if !(ll.is_finite() && lr.is_finite() && ul.is_finite()) || right.length() < 1e-6 || up.length() < 1e-6 {
            bail!("{name}: the screen corners must be finite and distinct");
        }
        if right.normalize().dot(up.normalize()).abs() > 1e-3 {
            bail!(
                "{name}: the screen's edges must be at right angles (lower_left→lower_right ⟂ lower_left→upper_left)"
            );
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
        Ok(Self {
            screen: Screen { lower_left: ll, lower_right: lr, upper_left: ul, width: w, height: h },
            eye_separation: f.stereo.eye_separation,
            output,
            model,
            tracker: f.tracker.source,
            body: f.tracker.body,
        })
    }

    /// Both eyes' cameras for a head pose, each `viewport` large.
    pub fn eyes(&self, head: &Pose, viewport: Viewport) -> [Camera; 2] {
        let (l, r) = eye_positions(head.position, head.rotation * DVec3::X, self.eye_separation);
        let s = Screen { width: viewport.width(), height: viewport.height(), ..self.screen };
        [s.camera(l, self.model, 0.05, 50.0), s.camera(r, self.model, 0.05, 50.0)]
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
    /// A recorded trace: (seconds, pose), sorted by time.
    Trace(Vec<(f64, Pose)>),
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

impl Head {
    pub fn from_source(src: &str, body: u32) -> Result<Self> {
        if let Some(file) =
            src.strip_prefix("file:").or_else(|| (src.ends_with(".trace") || src.ends_with(".txt")).then_some(src))
        {
            return Ok(Head::Trace(load_trace(Path::new(file), body)?));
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
            Head::Trace(samples) => {
                let span = samples.last().map_or(0.0, |s| s.0) - samples[0].0;
                let t = samples[0].0 + if span > 0.0 { t.rem_euclid(span) } else { 0.0 };
                let i = samples.partition_point(|s| s.0 <= t).saturating_sub(1);
                samples[i].1
            }
        }
    }
}

fn eye_view(eye: Eye, c: &Camera) -> EyeView {
    EyeView { eye, view: c.view, proj: c.proj, viewport: c.viewport }
}

/// Asks for both eyes at `ts`: one stereo request, or one request per eye-server.
pub(crate) fn request_stereo(clients: &[&Client], ts: u64, cams: &[Camera; 2], heuristic: DepthHeuristic) {
    match clients {
        [one] => one.request(RenderRequest {
            timestamp_ns: ts,
            eyes: vec![eye_view(Eye::Left, &cams[0]), eye_view(Eye::Right, &cams[1])],
            heuristic,
        }),
        _ => {
            for (k, c) in clients.iter().enumerate() {
                let eye = if k == 0 { Eye::Left } else { Eye::Right };
                c.request(RenderRequest { timestamp_ns: ts, eyes: vec![eye_view(eye, &cams[k])], heuristic });
            }
        }
    }
}

/// Both eyes for `ts`, from one stereo server or from two (one per eye), matched by timestamp.
pub(crate) fn matched(clients: &[&Client]) -> Option<(Arc<FramePair>, usize, Arc<FramePair>, usize)> {
    match clients {
        [one] => one.slot().latest().filter(|p| p.eyes.len() == 2).map(|p| (p.clone(), 0, p, 1)),
        [l, r] => newest_common(l.slot(), r.slot()).map(|(a, b)| (a, 0, b, 0)),
        _ => None,
    }
}

/// The stereo display loop on a simulated vsync clock; writes both eyes and report.json.
pub fn run_headless(
    clients: &[&Client],
    wall: &Wall,
    head: &Head,
    truth: Option<&dyn FrameSource>,
    heuristic: DepthHeuristic,
    o: &HeadlessOptions,
) -> Result<serde_json::Value> {
    anyhow::ensure!(matches!(clients.len(), 1 | 2), "one stereo server or one server per eye");
    let clock = clients[0];
    let vp = o.viewport;
    let period = Duration::from_secs_f64(1.0 / o.vsync_hz);
    let request = |ts: u64, cams: &[Camera; 2]| request_stereo(clients, ts, cams, heuristic);
    // Wait, outside the measured run, for a first matched pair. Two servers share the clock of
    // the first client: both got the same timestamps.
    let first = Instant::now();
    while matched(clients).is_none() {
        anyhow::ensure!(first.elapsed() < Duration::from_secs(60), "no matched stereo pair within 60 s");
        request(clock.now_ns(), &wall.eyes(&head.pose(0.0), vp));
        std::thread::sleep(period);
    }
    let mut rps = [Reprojector::new(), Reprojector::new()];
    let ticks = (o.seconds * o.vsync_hz).round() as usize;
    let (mut displayed, mut mismatches) = (0usize, 0usize);
    let mut ages = [Vec::new(), Vec::new()];
    let mut seen: [HashSet<u64>; 2] = Default::default();
    let mut shown_ts = HashSet::new();
    let mut psnr = [Vec::new(), Vec::new()];
    let mut holes = Vec::new();
    let mut samples = Vec::new();
    let mut sample: Option<[Vec<u8>; 2]> = None;
    let mut vsync = VsyncClock::new(o.vsync_hz);
    let start_ns = clock.now_ns();
    while vsync.tick < ticks {
        vsync.wait();
        let k = vsync.tick;
        let due_ns = start_ns + vsync.offset().as_nanos() as u64;
        let cams = wall.eyes(&head.pose(k as f64 / o.vsync_hz), vp);
        request(due_ns, &cams);
        for (e, c) in clients.iter().enumerate() {
            seen[if clients.len() == 2 { e } else { 0 }].extend(c.slot().recent().iter().map(|p| p.timestamp_ns));
        }
        let (lp, li, rp, ri) = matched(clients).expect("matched once, the slots never empty");
        let (lf, rf) = (&lp.eyes[li], &rp.eyes[ri]);
        mismatches += (lf.timestamp_ns != rf.timestamp_ns) as usize;
        shown_ts.insert(lf.timestamp_ns);
        // Frame-sequential shows one eye per vsync, left on even vsyncs; packed modes both.
        let eyes: &[usize] = match wall.output {
            Output::FrameSequential => &[k % 2][..],
            _ => &[0, 1],
        };
        let take_sample = k % o.sample_every.max(1) == 0;
        for &e in eyes {
            let f = if e == 0 { lf } else { rf };
            ages[e].push(due_ns.saturating_sub(f.timestamp_ns) as f64 * 1e-6);
            let img = rps[e].reproject(f, &cams[e], o.method);
            if take_sample && samples.len() < 48 {
                samples.push((e, cams[e], img.color.clone(), img.hole.clone()));
            }
        }
        if take_sample && sample.is_none() && k > ticks / 2 {
            sample =
                Some([0, 1].map(|e| rps[e].reproject(if e == 0 { lf } else { rf }, &cams[e], o.method).color.clone()));
        }
        displayed += 1;
        vsync.end_tick();
    }
    let (elapsed, missed) = (vsync.elapsed(), vsync.missed);
    // Quality against ground truth, after the run so it cannot disturb the loop.
    if let Some(t) = truth {
        for (e, cam, color, hole) in &samples {
            let gt = t.render_frame(cam, heuristic).map_err(anyhow::Error::msg)?;
            psnr[*e].push(rectified_psnr(color, hole, &gt.color));
            holes.push(hole_fraction(hole, |i| !gt.depth.is_hole(i)));
        }
    }
    std::fs::create_dir_all(&o.out)?;
    if let Some([l, r]) = &sample {
        let (w, h) = (vp.width() as usize, vp.height() as usize);
        write_rgba_png(&o.out.join("left.png"), w as u32, h as u32, l)?;
        write_rgba_png(&o.out.join("right.png"), w as u32, h as u32, r)?;
        let packed: Vec<u8> = match wall.output {
            Output::TopBottom => l.iter().chain(r).copied().collect(),
            _ => (0..h)
                .flat_map(|row| l[row * w * 4..(row + 1) * w * 4].iter().chain(&r[row * w * 4..(row + 1) * w * 4]))
                .copied()
                .collect(),
        };
        let (pw, ph) = if wall.output == Output::TopBottom { (w, 2 * h) } else { (2 * w, h) };
        write_rgba_png(&o.out.join("packed.png"), pw as u32, ph as u32, &packed)?;
    }
    // Timestamps one eye received that the other never did: only possible with two servers.
    let unmatched = if clients.len() == 2 { seen[0].symmetric_difference(&seen[1]).count() } else { 0 };
    let received = seen[0].len().max(seen[1].len());
    let age =
        |a: &mut Vec<f64>| json!({"p50": percentile(a, 0.5), "p95": percentile(a, 0.95), "p99": percentile(a, 0.99)});
    let mut all_ages: Vec<f64> = ages.iter().flatten().copied().collect();
    let all_psnr: Vec<f64> = psnr.iter().flatten().copied().filter(|p| p.is_finite()).collect();
    let report = json!({
        "displayed_frames": displayed,
        "missed_vsyncs": missed,
        "vsync_hz": o.vsync_hz,
        "frame_age_ms": age(&mut all_ages),
        "server_fps": received as f64 / elapsed,
        "display_fps": displayed as f64 / elapsed,
        "latency_ms": o.latency_ms,
        "psnr_db": {"p50": percentile(&mut all_psnr.clone(), 0.5), "min": all_psnr.iter().copied().fold(f64::INFINITY, f64::min)},
        "holes_fraction": {"p50": percentile(&mut holes.clone(), 0.5), "max": holes.iter().copied().fold(0.0, f64::max)},
        "stereo": {
            "unmatched_pairs": unmatched,
            "dropped_pairs": received.saturating_sub(shown_ts.len()),
            "eye_timestamp_mismatches": mismatches,
            "eye_order": "left-first",
            "output": wall.output.name(),
            "servers": clients.len(),
            "frame_age_ms_left": age(&mut ages[0]),
            "frame_age_ms_right": age(&mut ages[1]),
        },
        "width": vp.width(), "height": vp.height(),
        "machine": machine::machine(), "version": machine::VERSION,
    });
    write_json(&o.out.join("report.json"), &report)?;
    Ok(report)
}
