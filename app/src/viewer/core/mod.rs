//! One display core for every mode (`../shared/design-display-core.md`). Each vsync:
//!
//! 1. the driver's clock gives the vsync and its due time;
//! 2. the driver's pose source gives the eye cameras;
//! 3. [`DisplayCore::begin`] stamps and sends the request and takes the newest matched
//!    frames ([`session`]), logs the vsync ([`log`]) and sets each eye's source;
//! 4. the driver warps the eyes shown now ([`DisplayCore::warp`], or its own target for XR)
//!    and presents them;
//! 5. [`DisplayCore::end`] measures the vsync's work for the [`governor`].
//!
//! A mode is then a clock and a presenter: [`headless`] (a simulated clock, an offscreen
//! buffer), the window (surface Fifo), and OpenXR (`xrWaitFrame`, swapchain images).

pub mod eye;
pub mod governor;
pub mod grab;
pub mod headless;
pub mod log;
pub mod session;

use anyhow::Result;
use eye::{EyeReprojector, Warped};
use governor::{Governor, Level};
use log::{
    DisplayStats, FrameLog, FrameRecord, LeverReport, PredictionReport, QualityReport, Shown, StereoReport, P2, P3,
};
use reprojection::camera::GuardBand;
use reprojection::predict::{Horizon, Predictor, RigidPose};
use reprojection::reproject::{Image, Method};
use reprojection::{Camera, Lighting, Viewport};
use session::{EyeFrame, Session};
use std::time::Instant;

/// How the eyes reach the screen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    Mono,
    /// Left on even vsyncs, right on odd ones (shutter glasses). Locked to the vsync counter,
    /// so a missed vsync repeats an eye instead of swapping them.
    FrameSequential,
    SideBySide,
    TopBottom,
    /// Both eyes, each to its own image (XR swapchains).
    PerEye,
}

impl Layout {
    pub fn stereo(self) -> bool {
        self != Layout::Mono
    }

    pub fn name(self) -> &'static str {
        match self {
            Layout::Mono => "mono",
            Layout::FrameSequential => "frame-sequential",
            Layout::SideBySide => "side-by-side",
            Layout::TopBottom => "top-bottom",
            Layout::PerEye => "per-eye",
        }
    }

    /// One eye's viewport in an output of `out`.
    pub fn eye_viewport(self, out: Viewport) -> Viewport {
        let (w, h) = (out.width(), out.height());
        match self {
            Layout::SideBySide => Viewport::new((w / 2).max(1), h),
            Layout::TopBottom => Viewport::new(w, (h / 2).max(1)),
            _ => Viewport::new(w, h),
        }
    }

    /// Eye `e`'s rectangle (x, y, w, h; y down) in an output of `w`×`h`.
    pub fn rect(self, e: usize, w: u32, h: u32) -> (u32, u32, u32, u32) {
        let ev = self.eye_viewport(Viewport::new(w, h));
        match self {
            Layout::SideBySide => (e as u32 * ev.width(), 0, ev.width(), ev.height()),
            Layout::TopBottom => (0, e as u32 * ev.height(), ev.width(), ev.height()),
            _ => (0, 0, w, h),
        }
    }

    /// What vsync `k` shows, and which eyes.
    pub fn shown(self, k: u64) -> (Shown, &'static [usize]) {
        match self {
            Layout::Mono => (Shown::Mono, &[0]),
            Layout::FrameSequential if k % 2 == 0 => (Shown::Left, &[0]),
            Layout::FrameSequential => (Shown::Right, &[1]),
            _ => (Shown::Both, &[0, 1]),
        }
    }
}

/// Two-frame hole filling (post-rendering 3D warping, Mark et al. 1997).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Fill {
    /// Warp only the newest frame.
    Off,
    /// Warp the newest and one older frame (or, in stereo, the other eye's) with one depth test.
    TwoFrame,
}

impl Fill {
    pub fn name(self) -> &'static str {
        match self {
            Fill::Off => "off",
            Fill::TwoFrame => "two-frame",
        }
    }
}

/// The latency-hiding levers, each on or off by itself (issue: latency hiding that looks right).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Levers {
    /// How far ahead requests are predicted.
    pub predict: Horizon,
    /// How much wider than the display each request's field of view is.
    pub guard_band: GuardBand,
    pub fill: Fill,
    /// Lit at the server, or at the display from a normal buffer.
    pub lighting: Lighting,
    /// The time step asked for, for a time-varying volume (`--time`, `--fps`).
    pub playback: Option<Playback>,
    /// Not a latency lever but the warp's: the mesh keeps sloped quads
    /// (`Reprojector::slopes`, `--mesh-slopes`); on by default.
    pub mesh_slopes: bool,
    /// Frames are asked for this many times denser per side than the display (`--frame-scale`,
    /// 1 to 2; 1 by default): the warp then resamples a finer grid.
    pub frame_scale: f64,
}

impl Default for Levers {
    /// Every lever off: the display as it was before them.
    fn default() -> Self {
        Self {
            predict: Horizon::Off,
            guard_band: GuardBand::Deg(0.0),
            fill: Fill::Off,
            lighting: Lighting::Server,
            playback: None,
            mesh_slopes: true,
            frame_scale: 1.0,
        }
    }
}

/// A time-varying volume's clock: step `start` at the display's start, `fps` steps per second
/// after it (0: paused). The server takes the step modulo its count, so playing loops.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Playback {
    pub start: f64,
    pub fps: f64,
}

impl Playback {
    /// The step to ask for at `t_ms` of display time.
    pub fn step_at(&self, t_ms: f64) -> u64 {
        let s = self.position(t_ms);
        if s.is_finite() && s > 0.0 {
            s.floor() as u64
        } else {
            0
        }
    }

    fn position(&self, t_ms: f64) -> f64 {
        self.start + self.fps * t_ms * 1e-3
    }

    /// Paused at `t_ms` where playing, else playing on from there at `fps` (at least 1).
    pub fn toggled(self, t_ms: f64, fps: f64) -> Self {
        let at = self.position(t_ms).max(0.0).floor();
        if self.fps > 0.0 {
            Self { start: at, fps: 0.0 }
        } else {
            let fps = if fps > 0.0 { fps } else { 1.0 };
            Self { start: at - fps * t_ms * 1e-3, fps }
        }
    }

    /// Paused, `by` steps from the step at `t_ms` (never before step 0).
    pub fn stepped(self, t_ms: f64, by: f64) -> Self {
        Self { start: (self.position(t_ms).max(0.0).floor() + by).max(0.0), fps: 0.0 }
    }
}

/// The fill frame: of the frames kept, the one seen from farthest away (the largest angle at
/// the volume's centre between its eye and the newest's), as it sees most of what the newest
/// does not. Past [`FILL_MAX_DEG`] a frame shares too little with the newest to fill its holes.
/// The candidates are the eye's recent frames and, in stereo, the other eye's newest.
pub const FILL_MAX_DEG: f64 = 25.0;
/// Frames kept per eye as fill candidates.
const FILL_KEEP: usize = 12;

/// The fill frame for `newest` among `candidates` (see [`FILL_MAX_DEG`]), with its parallax.
pub fn choose_fill<'a>(
    newest: &EyeFrame,
    candidates: impl Iterator<Item = &'a EyeFrame>,
) -> Option<(f64, &'a EyeFrame)> {
    candidates
        .filter(|c| (c.source(), c.index) != (newest.source(), newest.index))
        .map(|c| (parallax_deg(c.frame(), newest.frame()), c))
        .filter(|(deg, _)| *deg > 0.0 && *deg <= FILL_MAX_DEG)
        .max_by(|a, b| a.0.total_cmp(&b.0))
}

fn parallax_deg(a: &reprojection::Frame25D, b: &reprojection::Frame25D) -> f64 {
    let (ea, eb) = (a.camera().eye_position(), b.camera().eye_position());
    if ea.length() < 1e-9 || eb.length() < 1e-9 {
        return 0.0;
    }
    ea.angle_between(eb).to_degrees()
}

/// One vsync from the driver's clock.
#[derive(Clone, Copy, Debug)]
pub struct Tick {
    /// The vsync counter: missed vsyncs count.
    pub vsync: u64,
    /// Since the run started.
    pub t_ms: f64,
    /// When it is on screen, in the clock request timestamps use.
    pub due_ns: u64,
}

/// What [`DisplayCore::begin`] decided for one vsync.
pub struct Plan {
    /// The eyes to warp and present now.
    pub draw: &'static [usize],
    /// Each eye's frame.
    pub frames: Vec<EyeFrame>,
    /// Each eye's target camera, at the output's size.
    pub cams: Vec<Camera>,
    pub level: Level,
}

impl Plan {
    /// Eye `e`'s camera at the level's internal resolution.
    pub fn warp_camera(&self, e: usize) -> Camera {
        let c = self.cams[e];
        let s = self.level.scale;
        Camera { viewport: Viewport::new((c.viewport.width() / s).max(1), (c.viewport.height() / s).max(1)), ..c }
    }

    /// The method eye `e` is warped with. A frame coarser than the target (the server lowered
    /// its resolution) drawn as points is a mosaic of its pixels' footprints
    /// (`warp::point_footprint`), so it is drawn as a mesh, which interpolates.
    pub fn method(&self, e: usize) -> Method {
        self.method_onto(e, self.warp_camera(e).viewport)
    }

    /// [`Self::method`] for a presenter that warps onto `target` itself rather than at the
    /// level's internal resolution (OpenXR draws into the full swapchain image): judged
    /// against the scaled target, a half-size frame at `points/2` kept points (and, before
    /// points covered their footprint, lit a quarter of the headset's image).
    pub fn method_onto(&self, e: usize, target: Viewport) -> Method {
        coverable(self.level.method, self.frames[e].frame().viewport, target)
    }
}

/// `method`, or a mesh where `source` is more than a quarter coarser than `target` along either
/// axis: its points would be blocks of its footprint there.
fn coverable(method: Method, source: Viewport, target: Viewport) -> Method {
    let coarse = |s: u32, t: u32| 4 * u64::from(s) < 3 * u64::from(t);
    match method {
        Method::Points if coarse(source.width(), target.width()) || coarse(source.height(), target.height()) => {
            Method::Mesh
        }
        m => m,
    }
}

pub struct DisplayCore<'c, E> {
    pub session: Session<'c>,
    pub eyes: Vec<E>,
    pub layout: Layout,
    pub reproject: bool,
    pub governor: Governor,
    pub log: FrameLog,
    period_ms: f64,
    pool: rayon::ThreadPool,
    began: Option<Instant>,
    /// Each vsync's work (begin → end), ms.
    pub work_ms: Vec<f64>,
    /// The hands (see [`Self::hand_input`]); their grab is the volume's pose, part of
    /// every model-view.
    pub hands: grab::Hands,
    /// The latency-hiding levers; set with [`Self::set_levers`].
    pub levers: Levers,
    predictors: Vec<Predictor>,
    /// Each vsync's guard band, degrees.
    pub guard_deg: Vec<f64>,
    /// Per eye: recent frames, newest last (fill candidates).
    history: Vec<std::collections::VecDeque<EyeFrame>>,
    /// Vsyncs that warped a fill frame, and its parallax to the newest, degrees.
    pub fill_deg: Vec<f64>,
    /// Predictions not yet due: (target time ms, eye, predicted pose, pose when asked).
    pending: std::collections::VecDeque<(f64, usize, RigidPose, RigidPose)>,
    /// The eyes of the last vsync whose cameras were usable, and how many were not (a head on
    /// a wall's plane has no frustum).
    last_good: Option<Vec<Camera>>,
    pub(crate) degenerate: u64,
    pub prediction: PredictionStats,
}

/// Prediction error, scored at the first vsync at or after each prediction's target time
/// against the pose seen then (within a vsync of the target).
#[derive(Clone, Debug, Default)]
pub struct PredictionStats {
    pub horizon_ms: Vec<f64>,
    pub error_deg: Vec<f64>,
    /// Position error in scene units × 1000 (millimetres where a unit is a metre: the wall's
    /// tracker space, and the walk's volume of 1 m).
    pub error_mm: Vec<f64>,
    /// The same, had the request carried the current pose (prediction off).
    pub unpredicted_deg: Vec<f64>,
}

impl<'c, E: EyeReprojector> DisplayCore<'c, E> {
    /// `eyes`: one (mono) or two. The display's CPU work runs on its own pool of
    /// `display_threads`, never on the global pool the in-process servers render on.
    pub fn new(
        session: Session<'c>,
        eyes: Vec<E>,
        layout: Layout,
        method: Method,
        vsync_hz: f64,
        adapt: bool,
        display_threads: usize,
    ) -> Result<Self> {
        anyhow::ensure!(eyes.len() == if layout.stereo() { 2 } else { 1 }, "one reprojector per eye");
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(display_threads.max(1))
            .thread_name(|i| format!("display-{i}"))
            .build()?;
        let period_ms = 1e3 / vsync_hz;
        Ok(Self {
            session,
            eyes,
            layout,
            reproject: true,
            governor: Governor::new(method, period_ms, adapt),
            log: FrameLog::default(),
            period_ms,
            pool,
            began: None,
            work_ms: Vec::new(),
            levers: Levers::default(),
            hands: grab::Hands::default(),
            predictors: (0..2).map(|_| Predictor::default()).collect(),
            guard_deg: Vec::new(),
            history: vec![Default::default(); 2],
            fill_deg: Vec::new(),
            pending: Default::default(),
            last_good: None,
            degenerate: 0,
            prediction: PredictionStats::default(),
        })
    }

    /// The prediction horizon now, ms: 0 when off; auto is the measured round trip plus one
    /// vsync (a frame that arrives waits on average half a vsync for its turn, and is on
    /// screen half a vsync later).
    pub fn horizon_ms(&self) -> f64 {
        match self.levers.predict {
            Horizon::Off => 0.0,
            Horizon::Ms(ms) => ms,
            Horizon::Auto => self.latency_ms(),
        }
    }

    /// Request to screen: the measured round trip plus one vsync.
    fn latency_ms(&self) -> f64 {
        self.session.round_trip_ms().unwrap_or(0.0) + self.period_ms
    }

    /// Sets the levers. Without reprojection the frame is shown as it came, so it must come
    /// lit (each request's lighting follows `reproject` as it is then: see `begin_with`).
    pub fn set_levers(&mut self, levers: Levers) {
        let lighting = if self.reproject { levers.lighting } else { Lighting::Server };
        self.levers = Levers { lighting, ..levers };
        for eye in &mut self.eyes {
            eye.set_mesh_slopes(levers.mesh_slopes);
        }
        if self.reproject && levers.fill == Fill::TwoFrame {
            self.governor.offer_fill();
        }
    }

    /// The guard band now for the eyes asked for (`cams`), degrees: none without reprojection (the
    /// frame is shown as is). An auto margin holds its largest value of the last second, so a
    /// head that slows between turns keeps the band it will need again.
    pub fn guard_band_deg(&self, cams: &[Camera]) -> f64 {
        if !self.reproject {
            return 0.0;
        }
        let speed = self.predictors[0].angular_speed_deg_s();
        let now = self.levers.guard_band.margin_deg(speed, self.latency_ms(), self.content_overhang_deg(cams));
        if self.levers.guard_band != GuardBand::Auto {
            return now;
        }
        let hold = (1e3 / self.period_ms) as usize;
        self.guard_deg.iter().rev().take(hold).copied().fold(now, f64::max)
    }

    /// How far the newest frames' content reaches past the edges of the display's `cams`, on
    /// the worst eye ([`Camera::content_overhang_deg`]); `None` when any eye cannot tell.
    fn content_overhang_deg(&self, cams: &[Camera]) -> Option<f64> {
        let m = self.session.last()?;
        if m.eyes.len() != cams.len() {
            return None;
        }
        m.eyes.iter().zip(cams).try_fold(f64::NEG_INFINITY, |worst, (e, cam)| {
            let rect = e.pair.content.get(e.index).copied().flatten()?;
            Some(worst.max(e.frame().camera().content_overhang_deg(rect, cam)?))
        })
    }

    /// Keeps eye `e`'s newest frame as a future fill candidate, and picks this vsync's fill.
    fn fill_for(&mut self, e: usize, m: &session::Matched) -> Option<EyeFrame> {
        let newest = &m.eyes[e];
        let h = &mut self.history[e];
        if h.back().is_none_or(|b| b.source() != newest.source()) {
            h.push_back(newest.clone());
            if h.len() > FILL_KEEP {
                h.pop_front();
            }
        }
        if self.levers.fill == Fill::Off || !self.governor.level().fill {
            return None;
        }
        let other = m.eyes.get(1 - e.min(1)).filter(|_| m.eyes.len() == 2);
        // A fill frame of another time step would mix steps within one image.
        let same_step = h.iter().filter(|f| f.pair.step == newest.pair.step);
        let (deg, best) = choose_fill(newest, same_step.chain(other))?;
        self.fill_deg.push(deg);
        Some(best.clone())
    }

    /// Requests `cams` predicted `horizon_ms` ahead (constant velocity, per eye; see
    /// `reprojection::predict`), then as [`Self::begin_with`]. The predicted pose replaces
    /// the view; the projection stays.
    pub fn begin(&mut self, tick: &Tick, cams: &[Camera]) -> Option<Plan> {
        self.begin_remade(tick, cams, &|_, c, p| Camera { view: p.view_like(&c.view), ..*c })
    }

    /// As [`Self::begin`], with the request's camera for eye `e` made by `remake` from the
    /// current camera and the predicted pose (a wall's off-axis projection follows the eye).
    pub fn begin_remade(
        &mut self,
        tick: &Tick,
        cams: &[Camera],
        remake: &dyn Fn(usize, &Camera, RigidPose) -> Camera,
    ) -> Option<Plan> {
        if !cams.iter().all(usable) {
            // Nothing of this pose goes into the predictors; begin_with refuses it.
            return self.begin_with(tick, cams, cams, 0.0);
        }
        let h = self.horizon_ms();
        let mut request = cams.to_vec();
        for (e, c) in cams.iter().enumerate() {
            self.predictors[e].push(tick.t_ms * 1e-3, RigidPose::of_view(&c.view));
            if h > 0.0 {
                if let Some(p) = self.predictors[e].predict(h * 1e-3) {
                    request[e] = remake(e, c, p);
                }
            }
        }
        self.begin_with(tick, cams, &request, h)
    }

    /// Request, match and log one vsync (steps 3 and 4): `cams` are the eyes shown now,
    /// `request` the eyes asked for (predicted `horizon_ms` ahead by the driver, or `cams`).
    /// `None` before the first frame arrived.
    pub fn begin_with(&mut self, tick: &Tick, cams: &[Camera], request: &[Camera], horizon_ms: f64) -> Option<Plan> {
        // The volume's pose (a grab) joins every model-view: what is asked for and what is shown.
        let world_from_object = self.hands.grab.world_from_object;
        let moved = |cs: &[Camera]| -> Vec<Camera> {
            cs.iter().map(|c| Camera { view: c.view * world_from_object, ..*c }).collect()
        };
        let (cams, request) = (&moved(cams)[..], &moved(request)[..]);
        // A pose without a frustum is refused for this vsync: nothing is asked for it, and the
        // last good eyes are shown again, so the last good frame stays on screen.
        let refused;
        let (cams, request, horizon_ms) = if cams.iter().chain(request).all(usable) {
            self.last_good = Some(cams.to_vec());
            (cams, request, horizon_ms)
        } else {
            self.degenerate += 1;
            if self.degenerate.is_power_of_two() {
                tracing::warn!("vsync {}: an eye pose has no frustum (head on the screen plane?); refused", tick.vsync);
            }
            refused = self.last_good.clone().unwrap_or_default();
            if refused.len() != cams.len() {
                return None;
            }
            (&refused[..], &[][..], 0.0)
        };
        self.began = Some(Instant::now());
        self.log_missed(tick);
        self.score_predictions(tick, cams);
        let g = self.guard_band_deg(request);
        self.guard_deg.push(g);
        // Shown as it comes (a window can switch reprojection off), a frame must come lit.
        self.session.lighting = if self.reproject { self.levers.lighting } else { Lighting::Server };
        self.session.step = self.levers.playback.map(|p| p.step_at(tick.t_ms));
        let s = if self.reproject { self.levers.frame_scale } else { 1.0 };
        let request: Vec<Camera> = request
            .iter()
            .map(|c| c.with_guard_band(g))
            .map(|c| Camera { viewport: c.viewport.denser(s), ..c })
            .collect();
        let asked = !request.is_empty() && self.session.request(tick.due_ns, &request).is_some();
        if asked && horizon_ms > 0.0 && self.pending.len() < 4096 {
            for (e, (r, c)) in request.iter().zip(cams).enumerate() {
                let (predicted, asked) = (RigidPose::of_view(&r.view), RigidPose::of_view(&c.view));
                self.pending.push_back((tick.t_ms + horizon_ms, e, predicted, asked));
            }
            self.prediction.horizon_ms.push(horizon_ms);
        }
        let (shown, draw) = self.layout.shown(tick.vsync);
        let level = self.governor.level();
        let Some(m) = self.session.newest() else {
            self.log.push(FrameRecord {
                vsync: tick.vsync,
                t_ms: tick.t_ms,
                shown,
                missed: false,
                left: None,
                right: None,
                fresh: false,
                age_ms: vec![],
                level: level.name(),
                warp_deg: None,
            });
            return None;
        };
        if self.reproject {
            for e in 0..m.eyes.len() {
                let fill = self.fill_for(e, &m);
                self.eyes[e].set_source(&m.eyes[e], fill.as_ref());
            }
        }
        let age = |f: &EyeFrame| tick.due_ns as f64 * 1e-6 - f.pair.timestamp_ns as f64 * 1e-6;
        // The rotation the warp still has to make: the frame's pose to the eye's now.
        let warp_deg = draw
            .first()
            .map(|&e| RigidPose::of_view(&m.eyes[e].frame().view).angle_deg(&RigidPose::of_view(&cams[e].view)));
        self.log.push(FrameRecord {
            vsync: tick.vsync,
            t_ms: tick.t_ms,
            shown,
            missed: false,
            left: Some(m.eyes[0].source()),
            right: m.eyes.get(1).map(EyeFrame::source),
            fresh: m.fresh,
            age_ms: draw.iter().map(|&e| age(&m.eyes[e])).collect(),
            level: level.name(),
            warp_deg,
        });
        Some(Plan { draw, frames: m.eyes, cams: cams.to_vec(), level })
    }

    /// Warps eye `e` of `plan` into its own target (step 5).
    pub fn warp<'a>(&'a mut self, plan: &'a Plan, e: usize) -> Warped<'a> {
        if !self.reproject {
            let f = plan.frames[e].frame();
            if f.normals.is_none() {
                return Warped::Frame(f);
            }
            // Unlit (asked for before reprojection was switched off): lit at its own pose, by
            // points onto its own pixels.
            let eye = &mut self.eyes[e];
            eye.set_source(&plan.frames[e], None);
            let cam = f.camera();
            return self.pool.install(move || eye.warp(&cam, Method::Points, 1));
        }
        let (cam, method, scale) = (plan.warp_camera(e), plan.method(e), plan.level.scale);
        let eye = &mut self.eyes[e];
        self.pool.install(move || eye.warp(&cam, method, scale))
    }

    /// Takes the controllers' states for this vsync (before [`Self::begin`]; a wall's
    /// Flystick, a headset's hands): a grab moves the volume, the trigger sends the next
    /// transfer function, the stick steps time (paused) and the iso level.
    pub fn hand_input(
        &mut self,
        controllers: &[Option<grab::Controller>],
        object_from_tracker: glam::DMat4,
        t_ms: f64,
    ) {
        let (tf, steps) = self.hands.update(controllers, object_from_tracker);
        if let Some(tf) = tf {
            for c in self.session.clients() {
                c.set_transfer_function(&tf);
            }
        }
        if steps != 0 {
            let p = self.levers.playback.unwrap_or(Playback { start: 0.0, fps: 0.0 });
            self.levers.playback = Some(p.stepped(t_ms, steps as f64));
        }
    }

    /// Warps the newest frames once into `cams`, unlogged and untimed, before the first vsync,
    /// so the first measured vsync does not pay for the targets' allocation and the pool's
    /// first wake-up (it missed its vsync for that).
    pub fn warm_up(&mut self, cams: &[Camera]) {
        let Some(m) = self.session.newest() else { return };
        let level = self.governor.level();
        for (e, (f, cam)) in m.eyes.iter().zip(cams).enumerate() {
            let Some(eye) = self.eyes.get_mut(e) else { break };
            eye.set_source(f, None);
            let cam = *cam;
            self.pool.install(|| {
                let _ = eye.warp(&cam, level.method, level.scale);
            });
        }
    }

    /// Ends the vsync's work (step 6): the governor sees what it cost.
    pub fn end(&mut self, tick: &Tick) {
        if let Some(t) = self.began.take() {
            let ms = t.elapsed().as_secs_f64() * 1e3;
            self.work_ms.push(ms);
            self.governor.observe(tick.vsync, ms);
        }
    }

    /// Scores the predictions due by now against the poses shown now.
    fn score_predictions(&mut self, tick: &Tick, cams: &[Camera]) {
        while self.pending.front().is_some_and(|(t, ..)| *t <= tick.t_ms) {
            let (target, e, p, asked) = self.pending.pop_front().expect("checked");
            // Stale by more than two vsyncs (the loop stalled): not a fair score.
            if tick.t_ms - target > 2.0 * self.period_ms {
                continue;
            }
            let Some(c) = cams.get(e) else { continue };
            let now = RigidPose::of_view(&c.view);
            self.prediction.error_deg.push(p.angle_deg(&now));
            self.prediction.error_mm.push((p.position - now.position).length() * 1e3);
            // What prediction saves: the motion over the horizon, had the pose asked been sent.
            self.prediction.unpredicted_deg.push(asked.angle_deg(&now));
        }
    }

    /// The run's statistics, from the frame log, the governor, the predictor and the session.
    pub fn stats(&self) -> DisplayStats {
        use std::sync::atomic::Ordering::Relaxed;
        let clients = self.session.clients();
        let sum = |f: &dyn Fn(&net::client::ClientStats) -> u64| clients.iter().map(|c| f(c.stats())).sum::<u64>();
        DisplayStats {
            displayed_frames: self.log.displayed(),
            missed_vsyncs: self.log.missed(),
            frame_age_ms: P3::of(&self.log.ages()),
            warp_deg: P2::of(&self.log.warp_deg()),
            reprojection: if self.reproject { self.governor.level().method.name() } else { "none" },
            reproject_on: self.eyes[0].on(),
            pairs_received: sum(&|s| s.pairs_received.load(Relaxed)),
            pairs_refused: sum(&|s| s.pairs_refused.load(Relaxed)),
            no_new_match: self.session.fallbacks,
            degenerate_poses: self.degenerate,
            quality: QualityReport {
                budget_ms: self.governor.budget_ms,
                work_ms: P3::of(&self.work_ms),
                final_level: self.governor.level().name(),
                steps: self.governor.steps.clone(),
            },
            prediction: PredictionReport::of(&self.levers.predict, &self.prediction),
            levers: LeverReport {
                guard_band: match self.levers.guard_band {
                    GuardBand::Auto => "auto".into(),
                    GuardBand::Deg(d) => format!("{d}"),
                },
                guard_band_deg: P2::of(&self.guard_deg),
                fill: self.levers.fill.name(),
                fill_fraction: self.fill_deg.len() as f64 / (self.log.displayed() * self.eyes.len()).max(1) as f64,
                fill_parallax_deg: P2::of(&self.fill_deg),
                lighting: self.levers.lighting.name(),
                mesh_slopes: self.levers.mesh_slopes,
                frame_scale: self.levers.frame_scale,
            },
            stereo: self.layout.stereo().then(|| StereoReport {
                stats: self.log.stereo(self.layout == Layout::FrameSequential),
                unmatched_pairs: self.session.unmatched_pairs(),
                output: self.layout.name(),
                servers: clients.len(),
                lockstep_depth: self.session.lockstep_depth(),
                requests_held: self.session.held,
            }),
            time_steps: self.log.time_steps(),
            interaction: self.hands.seen.then(|| grab::InteractionReport::of(&self.hands.grab, &self.hands.actions)),
            machine: crate::machine::machine(),
            version: crate::machine::VERSION,
        }
    }

    /// Ends a vsync, less `harness` of work that was not the display's (a test harness
    /// keeping a sample): the governor judges the rest.
    pub fn end_less(&mut self, tick: &Tick, harness: std::time::Duration) {
        if let Some(t) = self.began.take() {
            let ms = t.elapsed().saturating_sub(harness).as_secs_f64() * 1e3;
            self.work_ms.push(ms);
            self.governor.observe(tick.vsync, ms);
        }
    }

    /// Vsyncs between the last one logged and `tick` were missed: the screen showed the last
    /// image again.
    fn log_missed(&mut self, tick: &Tick) {
        let Some(last) = self.log.records.last().filter(|l| l.vsync + 1 < tick.vsync).cloned() else { return };
        for k in last.vsync + 1..tick.vsync {
            let dt = (k - last.vsync) as f64 * self.period_ms;
            self.log.push(FrameRecord { vsync: k, t_ms: last.t_ms + dt, missed: true, ..last.clone() });
        }
    }
}

/// Nearest-neighbour upscale of a reprojected image to `w`×`h` (a lowered internal resolution,
/// shown full size).
pub fn upscale(img: &Image, w: u32, h: u32) -> (Vec<u8>, Vec<bool>) {
    if (img.width, img.height) == (w, h) {
        return (img.color.clone(), img.hole.clone());
    }
    let (mut color, mut hole) = (vec![0u8; w as usize * h as usize * 4], vec![true; w as usize * h as usize]);
    for y in 0..h as usize {
        let sy = (y * img.height as usize / h as usize).min(img.height as usize - 1);
        for x in 0..w as usize {
            let sx = (x * img.width as usize / w as usize).min(img.width as usize - 1);
            let (s, d) = (sy * img.width as usize + sx, y * w as usize + x);
            color[d * 4..d * 4 + 4].copy_from_slice(&img.color[s * 4..s * 4 + 4]);
            hole[d] = img.hole[s];
        }
    }
    (color, hole)
}

#[cfg(test)]
mod tests {
    use super::*;
    use net::slot::FramePair;
    use reprojection::{DepthPrecision, DepthRange, Eye, Frame25D};
    use std::sync::Arc;

    /// A pair of frames seen from orbit yaws (one per eye), at request `id`.
    fn pair(id: u64, yaws: &[f64]) -> Arc<FramePair> {
        let eyes = yaws
            .iter()
            .map(|&y| {
                let cam = Camera::orbit(1.0, y, 0.0, 0.0, 1.0, 45.0, Viewport::new(4, 4));
                let mut f = Frame25D::empty(&cam, DepthPrecision::Bits8, DepthRange { near: 0.1, far: 0.9 });
                f.eye = if yaws.len() == 1 {
                    Eye::Mono
                } else if y == yaws[0] {
                    Eye::Left
                } else {
                    Eye::Right
                };
                f
            })
            .collect();
        Arc::new(FramePair {
            timestamp_ns: id,
            request: id,
            eyes,
            render_ms: vec![0.0; yaws.len()],
            compress_ms: vec![0.0; yaws.len()],
            received_ns: 0,
            step: None,
            content: vec![],
        })
    }

    fn eye(p: &Arc<FramePair>, index: usize) -> EyeFrame {
        EyeFrame { pair: p.clone(), index }
    }

    /// The fill frame is the kept frame seen from farthest away, up to the limit; the newest
    /// itself never is; in stereo the other eye's frame competes, and wins when the head stood
    /// still (the kept frames are then nearly the newest's).
    #[test]
    fn the_fill_is_the_farthest_candidate_within_the_limit() {
        let newest = eye(&pair(10, &[0.0]), 0);
        let kept: Vec<EyeFrame> =
            [(7, 4.0), (8, -9.0), (9, 2.0), (6, 40.0)].iter().map(|&(id, y)| eye(&pair(id, &[y]), 0)).collect();
        let (deg, f) = choose_fill(&newest, kept.iter().chain([&newest])).unwrap();
        assert_eq!(f.source().request, 8, "the farthest within {FILL_MAX_DEG}°");
        assert!((deg - 9.0).abs() < 1e-6, "{deg}");
        assert!(choose_fill(&newest, [&newest].into_iter()).is_none());
        // Stereo: eyes 3° apart; the kept frames of the left eye all within 1°.
        let now = pair(20, &[0.0, 3.0]);
        let left = eye(&now, 0);
        let kept: Vec<EyeFrame> =
            [(18, 0.5), (19, -1.0)].iter().map(|&(id, y)| eye(&pair(id, &[y, y + 3.0]), 0)).collect();
        let right = eye(&now, 1);
        let (deg, f) = choose_fill(&left, kept.iter().chain([&right])).unwrap();
        assert_eq!((f.source().request, f.index), (20, 1), "the other eye");
        assert!((deg - 3.0).abs() < 1e-6);
    }

    /// Playback: the step follows display time at `fps`; space pauses on the step shown and
    /// resumes from it; `,` and `.` step from it, paused, never before 0.
    #[test]
    fn playback_pauses_resumes_and_steps_where_it_is() {
        let p = Playback { start: 2.0, fps: 10.0 };
        assert_eq!((p.step_at(0.0), p.step_at(450.0), p.step_at(1000.0)), (2, 6, 12));
        let paused = p.toggled(450.0, 10.0);
        assert_eq!((paused.step_at(450.0), paused.step_at(5000.0)), (6, 6));
        let playing = paused.toggled(2000.0, 4.0);
        assert_eq!((playing.step_at(2000.0), playing.step_at(3000.0)), (6, 10));
        assert_eq!(playing.stepped(3000.0, 1.0).step_at(9000.0), 11);
        assert_eq!(Playback { start: 0.0, fps: 0.0 }.stepped(0.0, -1.0).step_at(0.0), 0);
        // Resuming with no rate asked for plays at one step a second.
        assert_eq!(Playback { start: 3.0, fps: 0.0 }.toggled(0.0, 0.0).step_at(2000.0), 5);
    }

    /// A half-resolution frame (the server's rate control lowered it) warped as points onto a
    /// full-size target covers it with its pixels' 2×2 footprints (it was a grid of dots with
    /// three quarters holes before points covered their footprint); the plan still draws it as
    /// a mesh, which interpolates. A frame at the target's size keeps points.
    #[test]
    fn a_frame_coarser_than_the_target_is_not_drawn_as_points() {
        let at = |n| Camera::orbit(2.0, 0.0, 0.0, 0.0, 1.0, 30.0, Viewport::new(n, n));
        let (small, full) = (at(32), at(64));
        let mut f = Frame25D::empty(&small, DepthPrecision::Bits16, DepthRange { near: 0.1, far: 0.9 });
        for i in 0..(32 * 32) {
            f.color[4 * i..4 * i + 4].copy_from_slice(&[200, 100, 50, 255]);
            f.depth.set_code(i, 30_000);
        }
        let holes = |m: Method| {
            let mut rp = reprojection::reproject::Reprojector::new();
            let img = rp.reproject(&f, &full, m);
            img.hole_count() as f64 / img.hole.len() as f64
        };
        let (points, mesh) = (holes(Method::Points), holes(Method::Mesh));
        assert!(points < 0.1, "points from a half-size frame: {points:.3} holes");
        assert!(mesh < 0.1, "a mesh covers: {mesh:.3} holes");
        assert_eq!(coverable(Method::Points, small.viewport, full.viewport), Method::Mesh);
        assert_eq!(coverable(Method::Points, full.viewport, full.viewport), Method::Points);
        assert_eq!(coverable(Method::Points, Viewport::new(60, 64), full.viewport), Method::Points);
        assert_eq!(coverable(Method::Mesh, small.viewport, full.viewport), Method::Mesh);
        // At points/2 the window warps at half size, where the half-size frame's points
        // cover; a presenter that draws the full size itself must get the mesh.
        let p = Arc::new(FramePair { eyes: vec![f.clone()], ..(*pair(1, &[0.0])).clone() });
        let plan = Plan {
            draw: &[0],
            frames: vec![eye(&p, 0)],
            cams: vec![full],
            level: Level { method: Method::Points, scale: 2, fill: false },
        };
        assert_eq!(plan.warp_camera(0).viewport, small.viewport);
        assert_eq!(plan.method(0), Method::Points);
        assert_eq!(plan.method_onto(0, full.viewport), Method::Mesh);
    }
}

/// A camera the warp and the server can use: finite, with an invertible view and projection.
fn usable(c: &Camera) -> bool {
    let ok = |m: &glam::DMat4| m.is_finite() && m.determinant().is_normal();
    ok(&c.view) && ok(&c.proj)
}
