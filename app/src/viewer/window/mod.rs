//! The desktop window, a driver of the display core: its clock is the surface's Fifo
//! presentation, its presenter [`gfx::Gfx`]. Mono follows a mouse orbit; powerwall stereo a
//! tracked head in front of a wall, frame-sequential (the eye locked to the vsync counter) or
//! packed. Each eye reprojects on the GPU (sampled as it is) or on the CPU (uploaded) — the
//! CPU is faster on a software adapter such as lavapipe.
//!
//! Mouse: left drag orbits, right drag pans, wheel zooms. Keys: H depth heuristic, M
//! reprojection method, T transfer function, L simulated latency, R toggles reprojection, Tab
//! the HUD, Escape quits.

mod gfx;
mod hud;
mod input;

use super::core::eye::{CpuEye, EyeReprojector, GpuEye, Warped};
use super::core::governor::Governor;
use super::core::log::DisplayStats;
use super::core::session::{LockstepDepth, Session};
use super::core::{DisplayCore, Layout, Tick};
use super::powerwall::{Head, Wall};
use crate::viewer::core::Playback;
use anyhow::{anyhow, Result};
use gfx::Gfx;
use input::Orbit;
use net::client::Client;
use net::link::LinkParams;
use reprojection::reproject::Method;
use reprojection::{DepthHeuristic, Viewport};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use winit::application::ApplicationHandler;
use winit::event::{ElementState, MouseButton, MouseScrollDelta, WindowEvent};
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::keyboard::{Key, NamedKey};
use winit::window::{Window, WindowId};

/// Where the window reprojects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ReprojectOn {
    /// The GPU, unless the adapter is a software one (lavapipe): then the CPU.
    Auto,
    Cpu,
    Gpu,
}

pub struct WindowOptions {
    pub size: (u32, u32),
    pub reproject_on: ReprojectOn,
    pub radius: f64,
    pub heuristic: DepthHeuristic,
    pub method: Method,
    /// The T key's cycle: each transfer function's name, and what goes to the server.
    pub tfs: Vec<(String, String)>,
    pub latency_ms: f64,
    pub jitter: f64,
    /// Close after this long (tests, scripted runs).
    pub seconds: Option<f64>,
    /// Give up when no frame came within this long.
    pub connect_timeout: Duration,
    pub adapt: bool,
    pub lockstep: LockstepDepth,
    pub display_threads: usize,
    /// Where `frames.jsonl` goes when the window closes.
    pub out: PathBuf,
    pub levers: crate::viewer::core::Levers,
}

const LATENCIES: [f64; 6] = [0.0, 50.0, 100.0, 200.0, 300.0, 500.0];

/// Whether a window can be opened here at all.
pub fn display_available() -> bool {
    std::env::var_os("DISPLAY").is_some() || std::env::var_os("WAYLAND_DISPLAY").is_some()
}

/// Powerwall stereo in the window: the wall and the head source.
pub struct Stereo<'a> {
    pub wall: &'a Wall,
    pub head: &'a Head,
}

/// Runs the window until it is closed (or `seconds` pass), against one server or (stereo) one
/// per eye. Errors say why no window could open.
pub fn run(clients: &[&Client], opts: WindowOptions, stereo: Option<Stereo<'_>>) -> Result<()> {
    let event_loop = EventLoop::new().map_err(|e| anyhow!("cannot open a window: {e}"))?;
    event_loop.set_control_flow(ControlFlow::Poll);
    let layout = stereo.as_ref().map_or(Layout::Mono, |s| s.wall.output.layout());
    let session = Session::new(clients.to_vec(), layout.stereo(), opts.heuristic, opts.lockstep);
    let mut app = App {
        clients: clients.to_vec(),
        latency_index: LATENCIES.iter().position(|&l| l == opts.latency_ms).unwrap_or(2),
        opts,
        layout,
        stereo,
        session: Some(session),
        core: None,
        gfx: None,
        error: None,
        orbit: Orbit::default(),
        drag: None,
        cursor: (0.0, 0.0),
        reproject: true,
        tf_index: 0,
        start: Instant::now(),
        period_s: 1.0 / 60.0,
        frames: 0,
        fps: Rate::default(),
        server: Rate::default(),
        holes: 0.0,
        age_ms: 0.0,
        hud_open: true,
        last_vsync: None,
        content: None,
    };
    event_loop.run_app(&mut app).map_err(|e| anyhow!("window event loop: {e}"))?;
    if let Some(core) = &app.core {
        std::fs::create_dir_all(&app.opts.out)?;
        core.log.write_jsonl(&app.opts.out.join("frames.jsonl"))?;
        let st = core.log.stereo(layout == Layout::FrameSequential);
        let report = WindowReport {
            mode: if layout.stereo() { "window-powerwall" } else { "window" },
            vsyncs: core.log.records.len(),
            display: core.stats(),
        };
        crate::output::write_serialized(&app.opts.out.join("report.json"), &report)?;
        println!(
            "window: {} vsyncs, {} displayed, {} missed; quality {}{}",
            core.log.records.len(),
            core.log.displayed(),
            core.log.missed(),
            core.governor.level().name(),
            if layout.stereo() {
                format!("; {} mismatches, matched {:.1}%", st.mismatches, 100.0 * st.matched_fraction)
            } else {
                String::new()
            }
        );
    }
    match app.error.take() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// `report.json` of a window session.
#[derive(serde::Serialize)]
struct WindowReport {
    mode: &'static str,
    vsyncs: usize,
    #[serde(flatten)]
    display: DisplayStats,
}

/// Events per second over the last second.
#[derive(Default)]
struct Rate {
    since: Option<Instant>,
    last: u64,
    value: f64,
}

impl Rate {
    fn update(&mut self, total: u64) -> f64 {
        let now = Instant::now();
        let since = *self.since.get_or_insert(now);
        let dt = (now - since).as_secs_f64();
        if dt >= 1.0 {
            self.value = (total - self.last) as f64 / dt;
            self.last = total;
            self.since = Some(now);
        }
        self.value
    }
}

type Core<'c> = DisplayCore<'c, Box<dyn EyeReprojector>>;

struct App<'c> {
    clients: Vec<&'c Client>,
    opts: WindowOptions,
    layout: Layout,
    stereo: Option<Stereo<'c>>,
    /// Until the core is built (it needs the device for GPU eyes).
    session: Option<Session<'c>>,
    core: Option<Core<'c>>,
    gfx: Option<Gfx>,
    error: Option<anyhow::Error>,
    orbit: Orbit,
    drag: Option<MouseButton>,
    cursor: (f64, f64),
    reproject: bool,
    tf_index: usize,
    latency_index: usize,
    start: Instant,
    period_s: f64,
    frames: u64,
    fps: Rate,
    server: Rate,
    holes: f64,
    age_ms: f64,
    hud_open: bool,
    last_vsync: Option<u64>,
    /// The volume's rectangle (x, y, w, h in pixels) the HUD left in the last frame.
    content: Option<(u32, u32, u32, u32)>,
}

impl App<'_> {
    fn content(&self) -> (u32, u32, u32, u32) {
        let (w, h) = self.gfx.as_ref().map_or(self.opts.size, |g| (g.config.width, g.config.height));
        self.content.filter(|c| c.0 + c.2 <= w && c.1 + c.3 <= h && c.2 > 0 && c.3 > 0).unwrap_or((0, 0, w, h))
    }

    fn key(&mut self, key: &Key, el: &ActiveEventLoop) {
        match key {
            Key::Named(NamedKey::Escape) => el.exit(),
            Key::Named(NamedKey::Tab) => self.hud_open = !self.hud_open,
            Key::Character(c) => match c.to_lowercase().as_str() {
                "h" => {
                    let all = DepthHeuristic::ALL;
                    let i = all.iter().position(|h| *h == self.opts.heuristic).unwrap_or(0);
                    self.opts.heuristic = all[(i + 1) % all.len()];
                }
                "m" => {
                    self.opts.method = if self.opts.method == Method::Points { Method::Mesh } else { Method::Points };
                    if let Some(core) = &mut self.core {
                        core.governor = Governor::new(self.opts.method, self.period_s * 1e3, self.opts.adapt);
                        if core.levers.fill == crate::viewer::core::Fill::TwoFrame {
                            core.governor.offer_fill();
                        }
                    }
                }
                "t" if !self.opts.tfs.is_empty() => {
                    self.tf_index = (self.tf_index + 1) % self.opts.tfs.len();
                    for c in &self.clients {
                        c.set_transfer_function(&self.opts.tfs[self.tf_index].1);
                    }
                }
                "l" => {
                    self.latency_index = (self.latency_index + 1) % LATENCIES.len();
                    let l = LATENCIES[self.latency_index];
                    let p = LinkParams { latency_ms: l / 2.0, jitter: self.opts.jitter, bandwidth_mbit: None };
                    for c in &self.clients {
                        c.set_links(p, p);
                    }
                    self.opts.latency_ms = l;
                }
                "r" => self.reproject = !self.reproject,
                // A time-varying volume: play/pause, and one step back or on (pausing).
                k @ (" " | "," | ".") => self.playback_key(k),
                _ => {}
            },
            Key::Named(NamedKey::Space) => self.playback_key(" "),
            _ => {}
        }
    }

    /// Space plays or pauses a time-varying volume; `,` and `.` step back and on, paused.
    fn playback_key(&mut self, key: &str) {
        let t_ms = self.start.elapsed().as_secs_f64() * 1e3;
        let fps = self.resume_fps();
        if let Some(core) = &mut self.core {
            let p = core.levers.playback.unwrap_or(Playback { start: 0.0, fps: 0.0 });
            core.levers.playback = Some(match key {
                " " => p.toggled(t_ms, fps),
                "," => p.stepped(t_ms, -1.0),
                _ => p.stepped(t_ms, 1.0),
            });
        }
    }

    /// Steps per second the space key resumes at: --fps, else 10.
    fn resume_fps(&self) -> f64 {
        self.opts.levers.playback.map(|p| p.fps).filter(|f| *f > 0.0).unwrap_or(10.0)
    }

    /// The Fifo clock: the vsync counter from the time since the start and the refresh rate,
    /// so a late frame skips a count (and frame-sequential stereo keeps its eye order).
    fn tick(&self) -> Tick {
        let t = self.start.elapsed().as_secs_f64();
        // Each present takes at least one vsync, even where the refresh rate reported is off.
        let vsync = ((t / self.period_s).floor() as u64).max(self.last_vsync.map_or(0, |v| v + 1));
        Tick { vsync, t_ms: t * 1e3, due_ns: self.clients[0].now_ns() }
    }

    fn redraw(&mut self) -> Result<()> {
        let tick = self.tick();
        let (x, y, w, h) = self.content();
        let eye_vp = self.layout.eye_viewport(Viewport::new(w, h));
        let cams = match &self.stereo {
            Some(s) => s.wall.eyes(&s.head.pose(tick.t_ms * 1e-3), eye_vp).to_vec(),
            None => vec![self.orbit.camera(self.opts.radius, eye_vp)],
        };
        let (Some(core), Some(gfx)) = (self.core.as_mut(), self.gfx.as_mut()) else { return Ok(()) };
        core.session.heuristic = self.opts.heuristic;
        core.reproject = self.reproject;
        let mut rects = Vec::new();
        let mut level = core.governor.level().name();
        if let Some(st) = &self.stereo {
            core.hand_input(&[st.head.flystick(tick.t_ms * 1e-3).map(Into::into)], st.wall.model.inverse(), tick.t_ms);
        }
        let plan = match &self.stereo {
            Some(st) => core.begin_remade(&tick, &cams, &|_, c, p| st.wall.predicted_camera(c, p)),
            None => core.begin(&tick, &cams),
        };
        if let Some(plan) = plan {
            level = plan.level.name();
            self.age_ms = core.log.records.last().and_then(|r| r.age_ms.first().copied()).unwrap_or(f64::NAN);
            for &e in plan.draw {
                let src = plan.frames[e].frame();
                match core.warp(&plan, e) {
                    Warped::Image(img) => {
                        // Without ground truth in the window: pixels the warp lost, as a share
                        // of the frame's depth pixels.
                        let have = src.depth_coverage() * src.pixel_count() as f64;
                        let filled = (img.hole.len() - img.hole_count()) as f64;
                        self.holes = if have > 0.0 { (1.0 - filled / have).max(0.0) } else { 0.0 };
                        gfx.upload(e, &img.color, img.width, img.height);
                    }
                    Warped::Texture(t) => {
                        // The hole share needs a read-back: not worth it every frame.
                        self.holes = f64::NAN;
                        gfx.show_texture(e, t);
                    }
                    Warped::Frame(f) => {
                        self.holes = 0.0;
                        gfx.upload(e, &f.color, f.width, f.height);
                    }
                    Warped::Nothing => continue,
                }
                let (rx, ry, rw, rh) = self.layout.rect(e, w, h);
                rects.push((e, x + rx, y + ry, rw, rh));
            }
        }
        let state = hud::HudState {
            fps: self.fps.update(self.frames),
            server_fps: self
                .server
                .update(self.clients.iter().map(|c| c.stats().pairs_received.load(Ordering::Relaxed)).sum()),
            age_ms: self.age_ms,
            latency_ms: self.opts.latency_ms,
            holes: self.holes,
            method: if self.reproject { self.opts.method.name() } else { "no reprojection" },
            level,
            on: core.eyes[0].on(),
            heuristic: self.opts.heuristic.to_string(),
            tf: self.opts.tfs.get(self.tf_index).map(|t| t.0.clone()).unwrap_or_default(),
            stereo: self.stereo.as_ref().map(|s| s.wall.output.name()),
            refused: self.clients.iter().map(|c| c.stats().pairs_refused.load(Ordering::Relaxed)).sum(),
            time: core
                .log
                .records
                .iter()
                .rev()
                .find_map(|r| r.left?.step)
                .map(|step| (step, core.levers.playback.map_or(0.0, |p| p.fps))),
        };
        // The core's work ends here: presenting waits for the vsync (Fifo), which is no cost.
        core.end(&tick);
        self.last_vsync = Some(tick.vsync);
        let (open, mut toggled) = (self.hud_open, false);
        gfx.draw(&rects, |ctx| toggled = hud::show(ctx, open, &state))?;
        if toggled {
            self.hud_open = !self.hud_open;
        }
        // The volume gets the window left of the open HUD (the whole window when collapsed).
        let strip = if self.hud_open { (hud::STRIP * gfx.egui_ctx.pixels_per_point()).round() as u32 } else { 0 };
        let (ww, wh) = (gfx.config.width, gfx.config.height);
        self.content = Some(if ww > strip + 160 { (0, 0, ww - strip, wh) } else { (0, 0, ww, wh) });
        self.frames += 1;
        Ok(())
    }

    /// The core, once the presenter (and its device, for GPU eyes) exists.
    fn build_core(&mut self) -> Result<()> {
        let gfx = self.gfx.as_ref().expect("built after the presenter");
        let n = if self.layout.stereo() { 2 } else { 1 };
        let eyes: Vec<Box<dyn EyeReprojector>> = (0..n)
            .map(|_| match &gfx.gpu {
                Some(ctx) => Box::new(GpuEye::new(ctx, gfx.image_format())) as Box<dyn EyeReprojector>,
                None => Box::new(CpuEye::default()),
            })
            .collect();
        let hz = 1.0 / self.period_s;
        let session = self.session.take().expect("built once");
        let mut core = DisplayCore::new(
            session,
            eyes,
            self.layout,
            self.opts.method,
            hz,
            self.opts.adapt,
            self.opts.display_threads,
        )?;
        core.set_levers(self.opts.levers);
        core.hands =
            crate::viewer::core::grab::Hands::new(self.opts.tfs.get(self.tf_index).map_or("ramp", |t| t.1.as_str()));
        self.core = Some(core);
        Ok(())
    }
}

impl ApplicationHandler for App<'_> {
    fn resumed(&mut self, el: &ActiveEventLoop) {
        if self.gfx.is_some() {
            return;
        }
        // A useful size: the one asked for, but no more than 80 % of the monitor.
        let mut size = self.opts.size;
        if let Some(m) = el.primary_monitor().or_else(|| el.available_monitors().next()) {
            let ms = m.size();
            if ms.width > 0 && ms.height > 0 {
                size = (size.0.min(ms.width * 4 / 5).max(320), size.1.min(ms.height * 4 / 5).max(240));
            }
            if let Some(mhz) = m.refresh_rate_millihertz().filter(|&r| r >= 20_000) {
                self.period_s = 1000.0 / mhz as f64;
            }
        }
        let attrs = Window::default_attributes()
            .with_title("voxwarp")
            .with_inner_size(winit::dpi::PhysicalSize::new(size.0, size.1));
        let made = el
            .create_window(attrs)
            .map_err(|e| anyhow!("cannot create a window: {e}"))
            .and_then(|w| Gfx::new(Arc::new(w), self.opts.reproject_on));
        match made {
            Ok(g) => {
                self.gfx = Some(g);
                if let Err(e) = self.build_core() {
                    self.error = Some(e);
                    el.exit();
                }
            }
            Err(e) => {
                self.error = Some(e);
                el.exit();
            }
        }
    }

    fn window_event(&mut self, el: &ActiveEventLoop, _id: WindowId, event: WindowEvent) {
        let Some(gfx) = self.gfx.as_mut() else { return };
        if gfx.egui_state.on_window_event(&gfx.window, &event).consumed {
            return;
        }
        match event {
            WindowEvent::CloseRequested => el.exit(),
            WindowEvent::Resized(s) => gfx.resize(s.width, s.height),
            WindowEvent::MouseInput { state, button, .. } => {
                self.drag = (state == ElementState::Pressed).then_some(button);
            }
            WindowEvent::CursorMoved { position, .. } => {
                let (dx, dy) = (position.x - self.cursor.0, position.y - self.cursor.1);
                self.cursor = (position.x, position.y);
                match self.drag {
                    Some(MouseButton::Left) => self.orbit.drag(dx, dy),
                    Some(MouseButton::Right) => {
                        let h = self.content().3 as f64;
                        self.orbit.pan_by(dx, dy, self.opts.radius, h)
                    }
                    _ => {}
                }
            }
            WindowEvent::MouseWheel { delta, .. } => {
                let d = match delta {
                    MouseScrollDelta::LineDelta(_, y) => y as f64,
                    MouseScrollDelta::PixelDelta(p) => p.y / 40.0,
                };
                self.orbit.zoom(d);
            }
            WindowEvent::KeyboardInput { event, .. } if event.state == ElementState::Pressed => {
                self.key(&event.logical_key, el)
            }
            WindowEvent::RedrawRequested => {
                if let Err(e) = self.redraw() {
                    self.error = Some(e);
                    el.exit();
                }
            }
            _ => {}
        }
    }

    fn about_to_wait(&mut self, el: &ActiveEventLoop) {
        if self.opts.seconds.is_some_and(|s| self.start.elapsed() >= Duration::from_secs_f64(s)) {
            el.exit();
            return;
        }
        let none =
            self.clients.iter().all(|c| c.stats().pairs_received.load(std::sync::atomic::Ordering::Relaxed) == 0);
        if none && self.start.elapsed() >= self.opts.connect_timeout {
            let degenerate_poses = self.core.as_ref().map_or(0, |c| c.degenerate);
            self.error = Some(
                crate::viewer::core::headless::NoFrame {
                    waited_s: self.start.elapsed().as_secs_f64(),
                    degenerate_poses,
                }
                .into(),
            );
            el.exit();
            return;
        }
        if let Some(g) = &self.gfx {
            g.window.request_redraw();
        }
    }
}
