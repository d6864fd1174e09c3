//! `voxwarp demo`: an in-process render server and the display client on loopback, with a
//! simulated link, so latency hiding can be seen (or, headless, measured) on one machine.
//! `voxwarp view`: the display client against a running `voxwarp serve`.

use super::common::{parse_size, BackendArgs};
use crate::viewer::{self, path::Walk, HeadlessOptions};
use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use net::client::{Client, ClientConfig};
use net::link::LinkParams;
use net::server::{Server, ServerConfig};
use render_backend::catalog::VolumeCatalog;
use render_backend::RenderSettings;
use reprojection::{Catalog, DepthHeuristic, Viewport};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;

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
    /// Frame size WxH.
    #[arg(long, default_value = "640x360")]
    pub size: String,
    /// Reprojection method: points (the thesis) or mesh.
    #[arg(long, default_value = "mesh")]
    pub method: String,
    /// Depth heuristic the frames carry.
    #[arg(long, default_value = "relative-threshold")]
    pub heuristic: String,
    /// Show the newest frame as it arrived, without hiding latency, for comparison.
    #[arg(long)]
    pub no_reprojection: bool,
    /// Where headless runs write report.json and PNGs.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Close the window after this many seconds (default: when closed).
    #[arg(long)]
    pub window_seconds: Option<f64>,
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
}

impl DisplayArgs {
    fn headless_options(&self) -> Result<HeadlessOptions> {
        let vsync = self.vsync.unwrap_or(90.0);
        anyhow::ensure!([60.0, 90.0, 120.0].contains(&vsync), "--vsync must be 60, 90 or 120");
        anyhow::ensure!(self.seconds > 0.0 && self.seconds <= 3600.0, "--seconds must be in (0, 3600]");
        anyhow::ensure!(
            self.latency >= 0.0 && self.latency <= 10_000.0 && (0.0..=1.0).contains(&self.jitter),
            "--latency 0..=10000 ms, --jitter 0..=1"
        );
        if self.trace != "builtin:walk" && self.mode != Mode::Powerwall {
            bail!(
                "--trace {}: tracked heads (udp:ADDR:PORT, file:PATH) need --mode powerwall; use builtin:walk",
                self.trace
            );
        }
        let (w, h) = parse_size(&self.size)?;
        Ok(HeadlessOptions {
            vsync_hz: vsync,
            seconds: self.seconds,
            viewport: Viewport::new(w, h),
            method: self.method.parse()?,
            reproject: !self.no_reprojection,
            out: self.out.clone(),
            latency_ms: self.latency,
            sample_every: ((self.seconds * vsync) as usize / 24).max(1),
            display_threads: 1,
        })
    }

    /// The powerwall of `--config` (or the built-in one), its head source (`--trace` overrides
    /// the file's tracker), and the options with 120 Hz for frame-sequential unless `--vsync`.
    fn powerwall(&self) -> Result<(viewer::powerwall::Wall, viewer::powerwall::Head, HeadlessOptions)> {
        use viewer::powerwall::{Head, Output, Wall};
        let wall = match &self.config {
            Some(p) => Wall::load(p)?,
            None => Wall::default_wall(),
        };
        let source = if self.trace != "builtin:walk" { self.trace.clone() } else { wall.tracker.clone() };
        let head = Head::from_source(&source, wall.body)?;
        let mut opts = self.headless_options()?;
        if self.vsync.is_none() && wall.output == Output::FrameSequential {
            opts.vsync_hz = 120.0;
            opts.sample_every = ((opts.seconds * 120.0) as usize / 24).max(1);
        }
        Ok((wall, head, opts))
    }

    fn link(&self) -> LinkParams {
        LinkParams {
            latency_ms: self.latency / 2.0,
            jitter: self.jitter,
            bandwidth_mbit: (self.bandwidth > 0.0).then_some(self.bandwidth),
        }
    }

    /// Whether to run headless, saying why when falling back.
    fn resolve_headless(&self) -> Result<bool> {
        match (self.mode, self.headless) {
            (Mode::Headless, _) | (_, true) => Ok(true),
            (Mode::Powerwall, _) if viewer::window::display_available() => Ok(false),
            (Mode::Powerwall, _) => {
                eprintln!(
                    "voxwarp: no display found (DISPLAY and WAYLAND_DISPLAY are unset): falling back to headless"
                );
                Ok(true)
            }
            // OpenXR falls back to the desktop mode (it says so itself when it does).
            (Mode::Desktop | Mode::Openxr, false) if viewer::window::display_available() => Ok(false),
            (Mode::Openxr, false) => Ok(true),
            (Mode::Desktop, false) => {
                eprintln!(
                    "voxwarp: no display found (DISPLAY and WAYLAND_DISPLAY are unset): falling back to headless"
                );
                Ok(true)
            }
        }
    }

    /// Runs an OpenXR session when `--mode openxr`: `Ok(true)` when it ran, `Ok(false)` to go
    /// on in the desktop mode (after a one-line reason), an error with `--no-fallback`.
    fn try_openxr(&self, client: &Client) -> Result<bool> {
        if self.mode != Mode::Openxr {
            return Ok(false);
        }
        let opts = viewer::xr::XrOptions {
            frames: self.xr_frames,
            method: self.method.parse()?,
            heuristic: self.heuristic.parse()?,
            distance: 0.8,
            size: 0.5,
            out: self.out.clone(),
        };
        match viewer::xr::run(client, &opts) {
            Ok(r) => {
                println!(
                    "openxr: {} frames ({} rendered, {} with a stereo pair) on {}, {}x{} per eye; frame age p50 {:.0} ms",
                    r["frames"], r["rendered_frames"], r["frames_with_pair"], r["runtime"], r["width"], r["height"],
                    r["frame_age_ms"]["p50"].as_f64().unwrap_or(f64::NAN)
                );
                println!("wrote {}", self.out.join("report.json").display());
                Ok(true)
            }
            Err(viewer::xr::XrError::Unavailable(why)) if self.no_fallback => {
                bail!("OpenXR unavailable: {why} (--no-fallback given)")
            }
            Err(viewer::xr::XrError::Unavailable(why)) => {
                eprintln!("voxwarp: OpenXR unavailable: {why}: falling back to the desktop mode");
                Ok(false)
            }
            Err(viewer::xr::XrError::Failed(e)) => Err(e.context("OpenXR session")),
        }
    }

    fn window_options(&self, radius: f64, tf: &str) -> Result<viewer::window::WindowOptions> {
        let (w, h) = parse_size(&self.size)?;
        let mut tfs = vec![tf.to_string()];
        tfs.extend(["iso:0.25", "translucent", "ramp", "gray"].iter().filter(|t| **t != tf).map(|t| t.to_string()));
        Ok(viewer::window::WindowOptions {
            size: (w.max(320), h.max(240)),
            reproject_on: self.reproject_on,
            radius,
            heuristic: self.heuristic.parse()?,
            method: self.method.parse()?,
            tfs,
            latency_ms: self.latency,
            jitter: self.jitter,
            seconds: self.window_seconds,
        })
    }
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
    /// Render servers: 1 (2 = one per eye comes with stereo).
    #[arg(long, default_value_t = 1)]
    pub servers: u32,
    #[command(flatten)]
    pub backend: BackendArgs,
}

fn report_summary(r: &serde_json::Value, out: &std::path::Path) {
    println!(
        "displayed {} frames at {} Hz, {} missed vsyncs; frame age p50 {:.0} ms, p99 {:.0} ms; server {:.1} fps; PSNR p50 {:.1} dB; holes p50 {:.1}%",
        r["displayed_frames"], r["vsync_hz"], r["missed_vsyncs"],
        r["frame_age_ms"]["p50"].as_f64().unwrap_or(f64::NAN), r["frame_age_ms"]["p99"].as_f64().unwrap_or(f64::NAN),
        r["server_fps"].as_f64().unwrap_or(f64::NAN), r["psnr_db"]["p50"].as_f64().unwrap_or(f64::NAN),
        100.0 * r["holes_fraction"]["p50"].as_f64().unwrap_or(f64::NAN),
    );
    println!("wrote {}", out.join("report.json").display());
}

pub fn demo(a: DemoArgs) -> Result<()> {
    if !matches!(a.servers, 1 | 2) {
        bail!("--servers {} must be 1 or 2 (one per eye)", a.servers);
    }
    if a.servers == 2 && a.display.mode != Mode::Powerwall {
        bail!("--servers 2 (one server per eye) needs a stereo mode: --mode powerwall");
    }
    let headless = a.display.resolve_headless()?;
    let opts = a.display.headless_options()?;
    let heuristic: DepthHeuristic = a.display.heuristic.parse()?;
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
    let settings = RenderSettings { shading: Some(Default::default()), ..RenderSettings::default() };
    let catalog = Arc::new(VolumeCatalog::new(vec![volume.clone()], None, a.tf.clone(), settings, kind));
    let truth =
        catalog.open(&volume, &a.tf).map_err(anyhow::Error::msg).with_context(|| format!("--volume {volume}"))?;
    let radius = super::common::load_with_progress(&volume, &Default::default())?.bounding_radius();
    let rt = tokio::runtime::Runtime::new()?;
    if a.display.mode == Mode::Powerwall {
        return powerwall_demo(&a, &rt, catalog, &*truth, heuristic, headless, radius);
    }
    let server =
        rt.block_on(Server::start(ServerConfig { bind: "127.0.0.1:0".parse()?, ..ServerConfig::default() }, catalog))?;
    let link = a.display.link();
    let client = {
        let _g = rt.enter();
        Client::spawn(ClientConfig { uplink: link, downlink: link, ..ClientConfig::new(server.local_addr()) })
    };
    if a.display.try_openxr(&client)? {
        drop(client);
        rt.block_on(server.shutdown());
        return Ok(());
    }
    if !headless {
        println!("voxwarp demo: {volume} through a simulated {} ms link, in a window", a.display.latency);
        match viewer::window::run(&client, a.display.window_options(radius, &a.tf)?) {
            Ok(()) => {
                drop(client);
                rt.block_on(server.shutdown());
                return Ok(());
            }
            Err(e) => eprintln!("voxwarp: {e:#}: falling back to headless"),
        }
    }
    println!(
        "voxwarp demo: {volume} through a simulated {} ms link, headless at {} Hz for {} s",
        a.display.latency, opts.vsync_hz, opts.seconds
    );
    let stats = server.stats().clone();
    let report = viewer::run_headless(
        &client,
        Walk { radius },
        Some(&*truth),
        heuristic,
        || stats.frames_rendered.load(Ordering::Relaxed),
        &opts,
    )?;
    drop(client);
    rt.block_on(server.shutdown());
    report_summary(&report.json, &opts.out);
    Ok(())
}

/// Head-tracked stereo on a simulated powerwall: one stereo server, or one server per eye.
fn powerwall_demo(
    a: &DemoArgs,
    rt: &tokio::runtime::Runtime,
    catalog: Arc<VolumeCatalog>,
    truth: &dyn reprojection::FrameSource,
    heuristic: DepthHeuristic,
    headless: bool,
    radius: f64,
) -> Result<()> {
    let (wall, head, opts) = a.display.powerwall()?;
    let source = if a.display.trace != "builtin:walk" { &a.display.trace } else { &wall.tracker };
    let mut servers = Vec::new();
    for _ in 0..a.servers {
        servers.push(rt.block_on(Server::start(
            ServerConfig { bind: "127.0.0.1:0".parse()?, ..ServerConfig::default() },
            catalog.clone(),
        ))?);
    }
    let link = a.display.link();
    let clients: Vec<Client> = {
        let _g = rt.enter();
        servers
            .iter()
            .map(|s| Client::spawn(ClientConfig { uplink: link, downlink: link, ..ClientConfig::new(s.local_addr()) }))
            .collect()
    };
    println!(
        "voxwarp demo: powerwall {:?}, {} server(s), head from {source}, {} Hz for {} s",
        wall.output, a.servers, opts.vsync_hz, opts.seconds
    );
    let refs: Vec<&Client> = clients.iter().collect();
    if !headless {
        let stereo = viewer::window::Stereo { wall: &wall, head: &head, clients: &refs };
        let wopts = a.display.window_options(radius, &a.tf)?;
        match viewer::window::run_with(refs[0], wopts, Some(stereo)) {
            Ok(()) => return Ok(()),
            Err(e) => eprintln!("voxwarp: {e:#}: falling back to headless"),
        }
    }
    let report = viewer::powerwall::run_headless(&refs, &wall, &head, Some(truth), heuristic, &opts)?;
    drop(refs);
    drop(clients);
    for s in servers {
        rt.block_on(s.shutdown());
    }
    report_summary(&report, &opts.out);
    println!(
        "stereo: {} eye timestamp mismatches, {} unmatched, {} dropped; eye order {}",
        report["stereo"]["eye_timestamp_mismatches"],
        report["stereo"]["unmatched_pairs"],
        report["stereo"]["dropped_pairs"],
        report["stereo"]["eye_order"]
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct ViewArgs {
    /// The render server, e.g. 127.0.0.1:7420.
    #[arg(long)]
    pub connect: String,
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

pub fn view(a: ViewArgs) -> Result<()> {
    let headless = a.display.resolve_headless()?;
    let opts = a.display.headless_options()?;
    let heuristic: DepthHeuristic = a.display.heuristic.parse()?;
    use std::net::ToSocketAddrs;
    let addr = a
        .connect
        .to_socket_addrs()
        .with_context(|| format!("--connect {}", a.connect))?
        .next()
        .with_context(|| format!("--connect {}: no address", a.connect))?;
    let truth = match &a.volume {
        Some(v) => {
            let c = VolumeCatalog::new(
                vec![v.clone()],
                None,
                a.tf.clone(),
                RenderSettings::default(),
                render_backend::BackendKind::Cpu(Default::default()),
            );
            Some(c.open(v, &a.tf).map_err(anyhow::Error::msg)?)
        }
        None => None,
    };
    let radius = match &a.volume {
        Some(v) => super::common::load_with_progress(v, &Default::default())?.bounding_radius(),
        None => 0.87,
    };
    let rt = tokio::runtime::Runtime::new()?;
    let link = a.display.link();
    let client = {
        let _g = rt.enter();
        Client::spawn(ClientConfig {
            uplink: link,
            downlink: link,
            token: a.token.clone(),
            scene: a.scene.clone(),
            tf: Some(a.tf.clone()),
            ..ClientConfig::new(addr)
        })
    };
    if a.display.mode == Mode::Powerwall {
        // One stereo server: both eyes in every request, matched by construction.
        let (wall, head, opts) = a.display.powerwall()?;
        let refs = [&client];
        if !headless {
            let stereo = viewer::window::Stereo { wall: &wall, head: &head, clients: &refs };
            match viewer::window::run_with(&client, a.display.window_options(radius, &a.tf)?, Some(stereo)) {
                Ok(()) => return Ok(()),
                Err(e) => eprintln!("voxwarp: {e:#}: falling back to headless"),
            }
        }
        let report = viewer::powerwall::run_headless(&refs, &wall, &head, truth.as_deref(), heuristic, &opts)?;
        report_summary(&report, &opts.out);
        return Ok(());
    }
    if a.display.try_openxr(&client)? {
        return Ok(());
    }
    if !headless {
        match viewer::window::run(&client, a.display.window_options(radius, &a.tf)?) {
            Ok(()) => return Ok(()),
            Err(e) => eprintln!("voxwarp: {e:#}: falling back to headless"),
        }
    }
    let stats = client.stats().clone();
    let report = viewer::run_headless(
        &client,
        Walk { radius },
        truth.as_deref(),
        heuristic,
        || stats.pairs_received.load(Ordering::Relaxed),
        &opts,
    )?;
    report_summary(&report.json, &opts.out);
    Ok(())
}
