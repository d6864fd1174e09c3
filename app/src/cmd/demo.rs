//! `voxwarp demo`: an in-process render server and the display client on loopback, with a
//! simulated link, so latency hiding can be seen (or, headless, measured) on one machine.
//! `voxwarp view`: the display client against a running `voxwarp serve`.

use super::common::{parse_size, BackendArgs};
use crate::viewer::core::eye::CpuEye;
use crate::viewer::core::headless::{self, Poses, Report};
use crate::viewer::core::session::{LockstepDepth, Session};
use crate::viewer::core::{DisplayCore, Fill, Layout, Levers, Playback};
use crate::viewer::powerwall::{Head, Wall};
use crate::viewer::{self, path::Walk, HeadlessOptions};
use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use net::client::{Client, ClientConfig};
use net::link::LinkParams;
use net::server::{Server, ServerConfig};
use render_backend::catalog::VolumeCatalog;
use render_backend::RenderSettings;
use reprojection::camera::GuardBand;
use reprojection::predict::Horizon;
use reprojection::reproject::Method;
use reprojection::{DepthHeuristic, Lighting, Viewport};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ServerPriority {
    Low,
    Normal,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum OnOff {
    On,
    Off,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Desktop,
    Powerwall,
    Openxr,
    Headless,
}

#[derive(clap::Args)]
pub struct DisplayArgs {
    #[arg(long, value_enum, default_value = "desktop")]
    pub mode: Mode,
    /// Same as --mode headless.
    #[arg(long)]
    pub headless: bool,
    /// Simulated round-trip latency in ms (half each way), with --jitter.
    #[arg(long, default_value_t = 100.0)]
    pub latency: f64,
    /// Jitter as a fraction of the latency.
    #[arg(long, default_value_t = 0.1)]
    pub jitter: f64,
    /// Bandwidth cap of the simulated link in Mbit/s (0: none).
    #[arg(long, default_value_t = 0.0)]
    pub bandwidth: f64,
    /// Rate control: the client acknowledges each pair, so the server renders only what the
    /// link delivers (off: for comparison).
    #[arg(long, value_enum, default_value = "on")]
    pub rate_control: OnOff,
    /// Seconds to run (headless).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Simulated vsync rate (headless): 60, 90 or 120; default 90, and 120 for frame-sequential stereo.
    #[arg(long)]
    pub vsync: Option<f64>,
    /// Powerwall configuration (wall.toml: screen corners, resolution, eye separation, output, tracker).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Head motion: builtin:walk; with --mode powerwall also udp:ADDR:PORT (live ART DTrack) or
    /// file:PATH (a recorded trace of `SECONDS 6d …` lines).
    #[arg(long, default_value = "builtin:walk")]
    pub trace: String,
    /// Frame size WxH (default 640x360 headless; the window opens at 1280x720 and the frames
    /// follow its size).
    #[arg(long)]
    pub size: Option<String>,
    /// Pose prediction: each request carries the eye pose predicted for when its frame will
    /// be on screen: off, auto (the measured round trip plus one vsync) or a horizon in ms.
    #[arg(long, default_value = "auto")]
    pub predict: Horizon,
    /// Render wider than the display by this margin on every side, and crop on display: auto
    /// (the measured angular speed × latency, at most 10°), off, or degrees.
    #[arg(long, default_value = "auto")]
    pub guard_band: GuardBand,
    /// Hole filling: two-frame warps an older frame (or the other eye's) with the newest into
    /// one depth test, so each fills the other's disocclusions.
    #[arg(long, value_enum, default_value = "two-frame")]
    pub fill: Fill,
    /// Where shaded transfer functions are lit: at the display every vsync from a normal
    /// buffer (deferred shading), or baked in at the server.
    #[arg(long, default_value = "display")]
    pub lighting: Lighting,
    /// Let the display give up quality before it misses a vsync (mesh → points → half and
    /// quarter internal resolution), and take it back when there is room.
    #[arg(long, value_enum, default_value = "on")]
    pub adapt: OnOff,
    /// The mesh also keeps quads whose depth jump their neighbours' slope predicts (a surface
    /// seen at a grazing angle), not only those within its discontinuity threshold; off: the
    /// threshold alone.
    #[arg(long, value_enum, default_value = "on")]
    pub mesh_slopes: OnOff,
    /// Ask for frames this many times denser per side than the display (1 to 2): the warp
    /// resamples a finer grid, for S² the render time and bytes. Reprojection only.
    #[arg(long, default_value_t = 1.0, value_parser = frame_scale)]
    pub frame_scale: f64,
    /// Two servers: how many requests may be unanswered by the slower (auto, 1..=64, or off:
    /// both asked every vsync, as before the lockstep).
    #[arg(long, default_value = "auto")]
    pub lockstep_depth: LockstepDepth,
    /// Threads of the display's own pool (default: every core; in-process servers render at a
    /// lower priority, so they take what the display leaves).
    #[arg(long)]
    pub display_threads: Option<usize>,
    /// Reprojection method: points (the thesis) or mesh.
    #[arg(long, default_value = "mesh")]
    pub method: Method,
    /// Depth heuristic the frames carry: a name (see `render --help`), or auto (from the
    /// transfer function: relative-threshold where it is opaque, midpoint where translucent).
    #[arg(long = "heuristic", default_value = "relative-threshold")]
    pub heuristic_arg: super::common::HeuristicArg,
    /// What --heuristic came to for this scene ([`DisplayArgs::resolve_heuristic`]), and why
    /// where auto chose it.
    #[arg(skip = DepthHeuristic::RelativeThreshold)]
    pub heuristic: DepthHeuristic,
    #[arg(skip)]
    pub heuristic_why: Option<String>,
    /// Show the newest frame as it arrived, without hiding latency, for comparison.
    #[arg(long)]
    pub no_reprojection: bool,
    /// Where headless runs write report.json and PNGs.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Close the window after this many seconds (default: when closed).
    #[arg(long)]
    pub window_seconds: Option<f64>,
    /// Give up when no frame came within this many seconds, and say why (default: 5 for view,
    /// 60 for demo, whose servers load the volume first).
    #[arg(long)]
    pub connect_timeout: Option<f64>,
    /// Where the window reprojects: auto (the GPU, but the CPU on a software adapter), cpu, gpu.
    #[arg(long, value_enum, default_value = "auto")]
    pub reproject_on: viewer::window::ReprojectOn,
    /// With --mode openxr: fail instead of falling back to the desktop mode when no OpenXR
    /// runtime (or no Vulkan through it) is available.
    #[arg(long)]
    pub no_fallback: bool,
    /// With --mode openxr: end the session (xrRequestExitSession) after this many frames.
    #[arg(long)]
    pub xr_frames: Option<usize>,
    /// A time-varying volume: the time step shown first (default 0).
    #[arg(long, value_parser = non_negative)]
    pub time: Option<f64>,
    /// A time-varying volume: time steps per second (0: paused; default 0).
    #[arg(long, value_parser = non_negative)]
    pub fps: Option<f64>,
}

pub(crate) fn frame_scale(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (1.0..=2.0).contains(&v) => Ok(v),
        _ => Err(format!("'{s}' is not a frame scale from 1 to 2")),
    }
}

pub(crate) fn non_negative(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 && v <= 1e6 => Ok(v),
        _ => Err(format!("'{s}' is not a number from 0 to 1e6")),
    }
}

impl DisplayArgs {
    pub fn levers(&self) -> Levers {
        Levers {
            predict: self.predict,
            guard_band: self.guard_band,
            fill: self.fill,
            lighting: self.lighting,
            mesh_slopes: self.mesh_slopes == OnOff::On,
            frame_scale: self.frame_scale,
            playback: (self.time.is_some() || self.fps.is_some())
                .then(|| Playback { start: self.time.unwrap_or(0.0), fps: self.fps.unwrap_or(0.0) }),
        }
    }

    fn size(&self, default: (u32, u32)) -> Result<(u32, u32)> {
        self.size.as_deref().map_or(Ok(default), parse_size)
    }

    fn headless_options(&self) -> Result<HeadlessOptions> {
        let vsync = self.vsync.unwrap_or(90.0);
        anyhow::ensure!([60.0, 90.0, 120.0].contains(&vsync), "--vsync must be 60, 90 or 120");
        anyhow::ensure!(self.seconds > 0.0 && self.seconds <= 3600.0, "--seconds must be in (0, 3600]");
        let connect_timeout = self.connect_timeout.unwrap_or(60.0);
        anyhow::ensure!(
            connect_timeout.is_finite() && (0.1..=3600.0).contains(&connect_timeout),
            "--connect-timeout must be 0.1 to 3600 seconds"
        );
        anyhow::ensure!(
            self.latency >= 0.0 && self.latency <= 10_000.0 && (0.0..=1.0).contains(&self.jitter),
            "--latency 0..=10000 ms, --jitter 0..=1"
        );
        anyhow::ensure!(self.display_threads.is_none_or(|t| (1..=256).contains(&t)), "--display-threads 1..=256");
        if self.trace != "builtin:walk" && self.mode != Mode::Powerwall {
            bail!(
                "--trace {}: tracked heads (udp:ADDR:PORT, file:PATH) need --mode powerwall; use builtin:walk",
                self.trace
            );
        }
        let (w, h) = self.size((640, 360))?;
        Ok(HeadlessOptions {
            vsync_hz: vsync,
            seconds: self.seconds,
            viewport: Viewport::new(w, h),
            out: self.out.clone(),
            latency_ms: self.latency,
            sample_every: ((self.seconds * vsync) as usize / 24).max(1),
            connect_timeout: std::time::Duration::from_secs_f64(connect_timeout),
            heuristic_why: self.heuristic_why.clone(),
        })
    }

    /// The powerwall of `--config` (or the built-in one) and its head source (`--trace`
    /// overrides the file's tracker).
    fn powerwall(&self) -> Result<(Wall, Head)> {
        let wall = match &self.config {
            Some(p) => Wall::load(p)?,
            None => Wall::default_wall(),
        };
        let source = if self.trace != "builtin:walk" { self.trace.clone() } else { wall.tracker.clone() };
        let head = Head::from_source(&source, wall.body)?;
        Ok((wall, head))
    }

    fn link(&self) -> LinkParams {
        LinkParams {
            latency_ms: self.latency / 2.0,
            jitter: self.jitter,
            bandwidth_mbit: (self.bandwidth > 0.0).then_some(self.bandwidth),
        }
    }

    fn client_config(&self, endpoint: net::client::Endpoint) -> ClientConfig {
        let link = self.link();
        ClientConfig {
            uplink: link,
            downlink: link,
            acks: self.rate_control == OnOff::On,
            ..ClientConfig::to(endpoint)
        }
    }

    fn display_threads(&self) -> usize {
        self.display_threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
    }

    /// Whether a window can be tried, saying why not when falling back.
    fn window_possible(&self) -> bool {
        if self.mode == Mode::Headless || self.headless {
            return false;
        }
        let ok = viewer::window::display_available();
        if !ok {
            eprintln!("voxwarp: no display found (DISPLAY and WAYLAND_DISPLAY are unset): falling back to headless");
        }
        ok
    }

    /// Fixes `heuristic` for the transfer function `tf`, and says what auto chose.
    pub fn resolve_heuristic(&mut self, tf: &str) {
        let (h, why) = self.heuristic_arg.resolve(tf);
        if let Some(why) = &why {
            tracing::info!("--heuristic auto for {tf}: {why}");
        }
        (self.heuristic, self.heuristic_why) = (h, why);
    }

    fn xr_options(&self, tf: &str) -> viewer::xr::XrOptions {
        viewer::xr::XrOptions {
            tf: tf.to_string(),
            frames: self.xr_frames,
            method: self.method,
            heuristic: self.heuristic,
            distance: 0.8,
            size: 0.5,
            out: self.out.clone(),
            adapt: self.adapt == OnOff::On,
            levers: self.levers(),
            connect_timeout: std::time::Duration::from_secs_f64(self.connect_timeout.unwrap_or(60.0)),
        }
    }

    fn window_options(&self, radius: f64, tf: &str) -> Result<viewer::window::WindowOptions> {
        let (w, h) = self.size((1280, 720))?;
        let mut tfs = vec![(tf.to_string(), super::common::wire_tf(tf)?)];
        tfs.extend(
            ["iso:0.25", "translucent", "ramp", "gray"]
                .iter()
                .filter(|t| **t != tf)
                .map(|t| (t.to_string(), t.to_string())),
        );
        Ok(viewer::window::WindowOptions {
            size: (w.max(320), h.max(240)),
            reproject_on: self.reproject_on,
            radius,
            heuristic: self.heuristic,
            method: self.method,
            tfs,
            latency_ms: self.latency,
            jitter: self.jitter,
            seconds: self.window_seconds,
            connect_timeout: std::time::Duration::from_secs_f64(self.connect_timeout.unwrap_or(60.0)),
            adapt: self.adapt == OnOff::On,
            lockstep: self.lockstep_depth,
            display_threads: self.display_threads(),
            out: self.out.clone(),
            levers: self.levers(),
        })
    }
}

/// What a display needs besides its clients: the scene's size, ground truth, a server counter.
struct Scene<'a> {
    radius: f64,
    tf: String,
    truth: Option<&'a headless::Truth>,
    server_frames: Box<dyn Fn() -> u64 + 'a>,
}

/// The one fallback chain of every display: OpenXR → window → headless.
fn display(d: &DisplayArgs, clients: &[&Client], scene: Scene<'_>) -> Result<()> {
    let stereo = if d.mode == Mode::Powerwall { Some(d.powerwall()?) } else { None };
    if d.mode == Mode::Openxr {
        anyhow::ensure!(clients.len() == 1, "--mode openxr takes one stereo server");
        match viewer::xr::run(clients[0], &d.xr_options(&scene.tf)) {
            Ok(r) => {
                println!(
                    "openxr: {} frames ({} rendered, {} with a stereo pair) on {}, {}x{} per eye; frame age p50 {:.0} ms; {} mismatches",
                    r.frames, r.rendered_frames, r.frames_with_pair, r.runtime, r.width, r.height,
                    r.display.frame_age_ms.p50, r.display.stereo.as_ref().map_or(0, |s| s.stats.mismatches)
                );
                println!("wrote {}", d.out.join("report.json").display());
                return Ok(());
            }
            Err(viewer::xr::XrError::Unavailable(why)) if d.no_fallback => {
                bail!("OpenXR unavailable: {why} (--no-fallback given)")
            }
            Err(viewer::xr::XrError::Unavailable(why)) => {
                eprintln!("voxwarp: OpenXR unavailable: {why}: falling back to the desktop mode")
            }
            Err(viewer::xr::XrError::Failed(e)) if e.is::<headless::NoFrame>() => {
                let nf = e.downcast::<headless::NoFrame>().expect("checked");
                bail!("{}", unserved(clients, &nf))
            }
            Err(viewer::xr::XrError::Failed(e)) => return Err(e.context("OpenXR session")),
        }
    }
    if d.window_possible() {
        let st = stereo.as_ref().map(|(wall, head)| viewer::window::Stereo { wall, head });
        match viewer::window::run(clients, d.window_options(scene.radius, &scene.tf)?, st) {
            Ok(()) => return Ok(()),
            Err(e) if e.is::<headless::NoFrame>() => {
                let nf = e.downcast::<headless::NoFrame>().expect("checked");
                bail!("{}", unserved(clients, &nf))
            }
            Err(e) => eprintln!("voxwarp: {e:#}: falling back to headless"),
        }
    }
    let report = headless(d, clients, &scene, stereo.as_ref().map(|(w, h)| (w, h)))?;
    report_summary(&report, &d.out);
    Ok(())
}

/// The headless display: a simulated vsync clock, judged against the ground truth.
fn headless(d: &DisplayArgs, clients: &[&Client], scene: &Scene<'_>, stereo: Option<(&Wall, &Head)>) -> Result<Report> {
    let mut o = d.headless_options()?;
    let (layout, poses) = match stereo {
        Some((wall, head)) => {
            if d.vsync.is_none() && wall.output == viewer::powerwall::Output::FrameSequential {
                o.vsync_hz = 120.0;
                o.sample_every = ((o.seconds * 120.0) as usize / 24).max(1);
            }
            (wall.output.layout(), Poses::Wall { wall, head })
        }
        None => (Layout::Mono, Poses::Walk(Walk { radius: scene.radius })),
    };
    println!(
        "voxwarp: headless {} at {} Hz for {} s, {} server(s), simulated {} ms round trip",
        layout.name(),
        o.vsync_hz,
        o.seconds,
        clients.len(),
        d.latency
    );
    let session = Session::new(clients.to_vec(), layout.stereo(), d.heuristic, d.lockstep_depth);
    let eyes = (0..if layout.stereo() { 2 } else { 1 }).map(|_| CpuEye::default()).collect();
    let mut core =
        DisplayCore::new(session, eyes, layout, d.method, o.vsync_hz, d.adapt == OnOff::On, d.display_threads())?;
    core.reproject = !d.no_reprojection;
    core.set_levers(d.levers());
    core.hands = crate::viewer::core::grab::Hands::new(&scene.tf);
    match headless::run(&mut core, &poses, scene.truth, &scene.server_frames, &o) {
        Err(e) if e.is::<headless::NoFrame>() => {
            let nf = e.downcast::<headless::NoFrame>().expect("checked");
            let why = unserved(clients, &nf);
            let r = Unserved {
                mode: layout.name(),
                ended_because: why.clone(),
                failure: clients.iter().find_map(|c| *c.stats().failure.lock().ok()?),
                waited_s: nf.waited_s,
                degenerate_poses: nf.degenerate_poses,
                connects: clients.iter().map(|c| c.stats().connects.load(Ordering::Relaxed)).sum(),
                pairs_received: clients.iter().map(|c| c.stats().pairs_received.load(Ordering::Relaxed)).sum(),
                last_error: clients.iter().find_map(|c| c.stats().last_error.lock().ok()?.clone()),
            };
            std::fs::create_dir_all(&d.out)?;
            crate::output::write_json(&d.out.join("report.json"), &serde_json::to_value(&r)?)?;
            bail!("{why}; wrote {}", d.out.join("report.json").display())
        }
        r => r,
    }
}

/// TLS for `view`: with --ca or --tls, and always off loopback. The certificate is checked
/// against the host as typed (or the address a manager or mDNS gave).
fn tls_for(a: &ViewArgs, endpoint: &net::client::Endpoint) -> Result<Option<(net::tls::TlsClient, String)>> {
    use super::resources::Connect;
    use net::client::Endpoint;
    let loopback = match endpoint {
        Endpoint::Server(s) => s.ip().is_loopback(),
        Endpoint::Manager { .. } => true,
    };
    if a.ca.is_none() && !a.tls && loopback {
        return Ok(None);
    }
    let client = match &a.ca {
        Some(ca) => net::tls::TlsClient::with_ca(ca).with_context(|| format!("--ca {}", ca.display()))?,
        None => net::tls::TlsClient::system()?,
    };
    // The name as typed; empty: the address each session goes to.
    let host = match &a.connect {
        Connect::Addr(s) => s.rsplit_once(':').map_or(s.as_str(), |(h, _)| h).trim_matches(['[', ']']).to_string(),
        _ => String::new(),
    };
    Ok(Some((client, host)))
}

/// `report.json` of a run that never got a frame, and why.
#[derive(serde::Serialize)]
struct Unserved {
    mode: &'static str,
    ended_because: String,
    failure: Option<net::client::Failure>,
    waited_s: f64,
    degenerate_poses: u64,
    connects: u64,
    pairs_received: u64,
    last_error: Option<String>,
}

/// Why no frame came, in the words of what to do about it.
fn unserved(clients: &[&Client], nf: &headless::NoFrame) -> String {
    use net::client::Failure;
    let waited = format!("no frame within {:.1} s", nf.waited_s);
    if nf.degenerate_poses > 0 && clients.iter().all(|c| c.stats().connects.load(Ordering::Relaxed) > 0) {
        return format!("{waited}: every eye pose had no frustum (is the head on the screen plane?)");
    }
    for c in clients {
        let s = c.stats();
        let text = s.last_error.lock().ok().and_then(|l| l.clone()).unwrap_or_default();
        let because = match *s.failure.lock().unwrap_or_else(|p| p.into_inner()) {
            Some(Failure::WrongToken) => "the server refused the token (wrong or missing --token)".to_string(),
            Some(Failure::Refused) => "nothing listens at that address (connection refused)".into(),
            Some(Failure::Unreachable) => "the address is unreachable (no answer)".into(),
            Some(Failure::Full) => format!("the server is full: {text}"),
            Some(Failure::Queued) => format!("still waiting for a server: {text}"),
            Some(Failure::Version) => format!("the server speaks another protocol: {text}"),
            Some(Failure::Tls) => {
                format!("TLS failed (is the server's certificate from --ca, and for this address?): {text}")
            }
            Some(Failure::Other) => text,
            None if s.connected.load(Ordering::Relaxed) => "connected, but the server sent no frame".into(),
            None => "no answer yet".into(),
        };
        return format!("{waited}: {because}");
    }
    waited
}

#[derive(clap::Args)]
pub struct DemoArgs {
    #[command(flatten)]
    pub display: DisplayArgs,
    /// Volume (default brainsmall when installed, else builtin:marschner-lobb).
    #[arg(long)]
    pub volume: Option<String>,
    #[arg(long, default_value = "iso:0.25")]
    pub tf: String,
    /// Ray-casting step in voxels (servers and ground truth alike): below 1, a sharp transfer
    /// function's render changes less from view to view, at more render time.
    #[arg(long, default_value_t = 1.0)]
    pub step: f32,
    /// Pre-integrated transfer function on the servers and the ground truth (see `render
    /// --preintegrated`): a longer step without the wood-grain rings that move with the view.
    #[arg(long)]
    pub preintegrated: bool,
    /// How the servers and the ground truth estimate the normal (see `render --gradient`).
    #[arg(long, value_enum, default_value = "central")]
    pub gradient: super::common::GradientArg,
    /// Depth on the servers (see `render --depth-bits`).
    #[command(flatten)]
    pub depth: super::common::DepthArgs,
    /// Colour on the wire: snap, raw or jpeg[:Q] (see `serve --color-codec`).
    #[arg(long, default_value = "snap", value_parser = super::common::parse_color_codec)]
    pub color_codec: super::common::ColorArg,
    #[command(flatten)]
    pub rate: super::common::RateArgs,
    /// Render servers: 1 (2 = one per eye comes with stereo).
    #[arg(long, default_value_t = 1)]
    pub servers: u32,
    /// Priority of the in-process servers' threads: low (they take what the display leaves) or
    /// normal (for comparison).
    #[arg(long, value_enum, default_value = "low")]
    pub server_priority: ServerPriority,
    /// Makes the right eye's server (with --servers 2) slower by this fraction of its render
    /// time: a test of the lockstep between unequal servers.
    #[arg(long, default_value_t = 0.0)]
    pub slowdown_right: f64,
    #[command(flatten)]
    pub backend: BackendArgs,
}

fn report_summary(r: &Report, out: &std::path::Path) {
    let d = &r.display;
    println!(
        "displayed {} frames at {} Hz, {} missed vsyncs; frame age p50 {:.0} ms, p99 {:.0} ms; server {:.1} fps; PSNR p50 {:.1} dB (stale {:.1} dB); holes p50 {:.1}%; quality {}",
        d.displayed_frames, r.vsync_hz, d.missed_vsyncs, d.frame_age_ms.p50, d.frame_age_ms.p99, r.server_fps,
        r.psnr_db.p50, r.psnr_no_reprojection_db.p50, 100.0 * r.holes_fraction.p50, d.quality.final_level,
    );
    let p = &d.prediction;
    println!(
        "prediction {}: horizon p50 {:.0} ms, error p50/p95 {:.2}/{:.2}° and {:.1}/{:.1} mm (unpredicted {:.2}/{:.2}°); warp p50/p95 {:.2}/{:.2}°",
        p.predict, p.horizon_ms.p50, p.error_deg.p50, p.error_deg.p95, p.error_mm.p50, p.error_mm.p95,
        p.unpredicted_deg.p50, p.unpredicted_deg.p95, d.warp_deg.p50, d.warp_deg.p95
    );
    if let Some(s) = &d.stereo {
        println!(
            "stereo {}: matched {:.1}% of vsyncs, {} mismatches, {} stale pairs shown, {} unmatched, eye order {}",
            s.output,
            100.0 * s.stats.matched_fraction,
            s.stats.mismatches,
            s.stats.stale_pairs_shown,
            s.unmatched_pairs,
            s.stats.eye_order
        );
    }
    println!("wrote {} and frames.jsonl", out.join("report.json").display());
}

/// In-process render servers on loopback, on a runtime of their own whose threads (and the
/// global rayon pool they render on) run at render priority, and one client per server.
struct Local {
    servers: Vec<Server>,
    clients: Vec<Client>,
    server_rt: tokio::runtime::Runtime,
    _client_rt: tokio::runtime::Runtime,
}

impl Local {
    fn start(
        n: u32,
        catalog: Arc<VolumeCatalog>,
        d: &DisplayArgs,
        slowdown_right: f64,
        low: bool,
        color_codec: net::wire::ColorCodec,
        rate: net::rate::RateConfig,
    ) -> Result<Self> {
        let server_rt = crate::priority::server_runtime(low)?;
        let client_rt = if low { crate::priority::client_runtime()? } else { tokio::runtime::Runtime::new()? };
        let mut servers = Vec::new();
        for k in 0..n {
            let slowdown = if k == 1 { slowdown_right } else { 0.0 };
            let cfg =
                ServerConfig { bind: "127.0.0.1:0".parse()?, slowdown, color_codec, rate, ..ServerConfig::default() };
            servers.push(server_rt.block_on(Server::start(cfg, catalog.clone()))?);
        }
        let clients = {
            let _g = client_rt.enter();
            // Each eye's link jitters on its own.
            (0..n as u64)
                .zip(&servers)
                .map(|(k, s)| {
                    Client::spawn(ClientConfig {
                        link_seed: 1 + 2 * k,
                        ..d.client_config(net::client::Endpoint::Server(s.local_addr()))
                    })
                })
                .collect()
        };
        Ok(Self { servers, clients, server_rt, _client_rt: client_rt })
    }

    fn shutdown(self) {
        drop(self.clients);
        for s in self.servers {
            self.server_rt.block_on(s.shutdown());
        }
    }
}

pub fn demo(mut a: DemoArgs) -> Result<()> {
    let tf = a.tf.clone();
    a.display.resolve_heuristic(&tf);
    // Before anything touches the global pool: the servers render there, below the display.
    if a.server_priority == ServerPriority::Low {
        crate::priority::lower_global_render_pool();
    }
    with_local(&a, |clients, scene| display(&a.display, clients, scene))
}

/// One headless run of the demo, as `eval latency` makes them: mono or the wall's stereo.
pub fn headless_report(a: &mut DemoArgs) -> Result<Report> {
    let tf = a.tf.clone();
    a.display.resolve_heuristic(&tf);
    let a = &*a;
    with_local(a, |clients, scene| {
        let stereo = if a.display.mode == Mode::Powerwall { Some(a.display.powerwall()?) } else { None };
        headless(&a.display, clients, &scene, stereo.as_ref().map(|(w, h)| (w, h)))
    })
}

/// Checks the flags, starts the in-process servers and their clients, runs `f`, and shuts
/// them down.
fn with_local<T>(a: &DemoArgs, f: impl FnOnce(&[&Client], Scene<'_>) -> Result<T>) -> Result<T> {
    let low = a.server_priority == ServerPriority::Low;
    if !matches!(a.servers, 1 | 2) {
        bail!("--servers {} must be 1 or 2 (one per eye)", a.servers);
    }
    if a.servers == 2 && a.display.mode != Mode::Powerwall {
        bail!("--servers 2 (one server per eye) needs a stereo mode: --mode powerwall");
    }
    // Flags are checked before anything starts.
    a.display.headless_options()?;
    if a.display.mode == Mode::Powerwall {
        a.display.powerwall()?;
    }
    let volume = a.volume.clone().unwrap_or_else(|| {
        if render_backend::io::brainsmall_path().exists() {
            "brainsmall".into()
        } else {
            "builtin:marschner-lobb".into()
        }
    });
    // One machine runs both sides: unless told otherwise the server leaves a core to the display.
    let mut backend = a.backend.clone();
    if backend.threads == 0 {
        backend.threads = std::thread::available_parallelism().map_or(1, |n| n.get().saturating_sub(1).max(1));
    }
    let kind = backend.kind()?;
    anyhow::ensure!(a.step > 0.0 && a.step <= 8.0, "--step {} must be in (0, 8]", a.step);
    let settings = RenderSettings {
        shading: Some(Default::default()),
        step_voxels: a.step,
        preintegrated: a.preintegrated,
        gradient: a.gradient.into(),
        ..a.depth.apply(RenderSettings::default())
    };
    let catalog = Arc::new(VolumeCatalog::new(vec![volume.clone()], None, a.tf.clone(), settings, kind));
    let truth = headless::Truth::open(catalog.clone(), &volume, &a.tf).with_context(|| format!("--volume {volume}"))?;
    let radius = super::common::load_with_progress(&volume, &Default::default())?.bounding_radius();
    anyhow::ensure!((0.0..=10.0).contains(&a.slowdown_right), "--slowdown-right must be in [0, 10]");
    let rate = a.rate.config(a.color_codec)?;
    let local = Local::start(a.servers, catalog, &a.display, a.slowdown_right, low, a.color_codec.codec, rate)?;
    println!(
        "voxwarp demo: {volume}, {} in-process server(s), simulated {} ms round trip",
        a.servers, a.display.latency
    );
    let stats: Vec<_> = local.servers.iter().map(|s| s.stats().clone()).collect();
    let refs: Vec<&Client> = local.clients.iter().collect();
    let scene = Scene {
        radius,
        tf: a.tf.clone(),
        truth: Some(&truth),
        server_frames: Box::new(move || stats.iter().map(|s| s.frames_rendered.load(Ordering::Relaxed)).sum()),
    };
    let r = f(&refs, scene);
    drop(refs);
    local.shutdown();
    r
}

#[derive(clap::Args)]
pub struct ViewArgs {
    /// The render server (e.g. 127.0.0.1:7420), a manager (manager:ADDR), or auto: a manager
    /// or server found on mDNS.
    #[arg(long)]
    pub connect: super::resources::Connect,
    /// The discovery pool for --connect auto.
    #[arg(long, default_value = net::discovery::DEFAULT_POOL)]
    pub pool: String,
    /// How long --connect auto listens for announcements, in seconds.
    #[arg(long, default_value_t = 3.0)]
    pub discover_s: f64,
    /// Verify the server's TLS certificate against this CA (PEM), and use TLS.
    #[arg(long)]
    pub ca: Option<PathBuf>,
    /// Use TLS on loopback too (off loopback it is always on), trusting --ca or the system's roots.
    #[arg(long)]
    pub tls: bool,
    /// Ask the manager (or auto) for a server with this backend: cpu, gpu or mpi.
    #[arg(long, value_parser = ["cpu", "gpu", "mpi"])]
    pub server_backend: Option<String>,
    #[command(flatten)]
    pub display: DisplayArgs,
    /// Token the server asks for.
    #[arg(long)]
    pub token: Option<String>,
    /// Scene to select on the server.
    #[arg(long)]
    pub scene: Option<String>,
    /// A local copy of the volume, to measure quality against ground truth.
    #[arg(long)]
    pub volume: Option<String>,
    #[arg(long, default_value = "iso:0.25")]
    pub tf: String,
}

pub fn view(mut a: ViewArgs) -> Result<()> {
    let tf = a.tf.clone();
    a.display.resolve_heuristic(&tf);
    a.display.connect_timeout.get_or_insert(5.0);
    a.display.headless_options()?;
    anyhow::ensure!(
        a.discover_s.is_finite() && (0.0..=600.0).contains(&a.discover_s),
        "--discover-s {}: must be 0 to 600 seconds",
        a.discover_s
    );
    let endpoint = super::resources::endpoint(
        &a.connect,
        &a.pool,
        a.scene.as_deref(),
        a.server_backend.as_deref(),
        std::time::Duration::from_secs_f64(a.discover_s),
    )?;
    let tls = tls_for(&a, &endpoint)?;
    let radius = match &a.volume {
        Some(v) => super::common::load_with_progress(v, &Default::default())?.bounding_radius(),
        None => 0.87,
    };
    let rt = crate::priority::client_runtime()?;
    let client = {
        let _g = rt.enter();
        Client::spawn(ClientConfig {
            token: a.token.clone(),
            scene: a.scene.clone(),
            tf: Some(super::common::wire_tf(&a.tf)?),
            tls,
            ..a.display.client_config(endpoint)
        })
    };
    let stats = client.stats().clone();
    // The truth is rendered as the server says its frames are (its Welcome's look): a shaded
    // server judged against an unshaded truth would score ~15 dB whatever the display does.
    let truth = match &a.volume {
        Some(v) => {
            let (v2, tf) = (v.clone(), a.tf.clone());
            let catalog_for = move |look: Option<&reprojection::Look>| -> Arc<dyn reprojection::Catalog> {
                let settings = RenderSettings::default();
                let settings = look.map_or(settings.clone(), |l| settings.with_look(l));
                let cpu = render_backend::BackendKind::Cpu(Default::default());
                Arc::new(VolumeCatalog::new(vec![v2.clone()], None, tf.clone(), settings, cpu))
            };
            let said = stats.clone();
            let look_now = move || said.look.lock().ok().and_then(|l| *l);
            Some(headless::Truth::following(catalog_for, look_now, v, &a.tf)?)
        }
        None => None,
    };
    let scene = Scene {
        radius,
        tf: a.tf.clone(),
        truth: truth.as_ref(),
        server_frames: Box::new(move || stats.pairs_received.load(Ordering::Relaxed)),
    };
    display(&a.display, &[&client], scene)
}
