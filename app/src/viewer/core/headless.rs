//! The headless driver: a simulated vsync clock and an offscreen presenter. Tick k is due at
//! k/Hz after the start; a tick whose work ends after the next one was due missed the vsyncs in
//! between. Sampled vsyncs keep their pose and image; after the run (so it cannot disturb the
//! loop) each is compared with a fresh rendering of that pose, and with the frame it came from
//! shown stale.

use super::eye::{EyeReprojector, Warped};
use super::log::DisplayStats;
use super::session::EyeFrame;
use super::{upscale, DisplayCore, Layout, Tick};
use crate::output::{percentile, write_rgba_png};
use crate::viewer::path::Walk;
use crate::viewer::powerwall::{Head, Wall};
use anyhow::Result;
use reprojection::metrics::{hole_fraction, psnr_masked, rectified_psnr, ssim};
use reprojection::reproject::{Image, Method, Reprojector};
use reprojection::{Camera, Frame25D, FrameSource, Lighting, Look, Viewport};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The border ring of `border_holes_fraction`, pixels.
pub const BORDER_PX: usize = 16;

pub struct HeadlessOptions {
    pub vsync_hz: f64,
    pub seconds: f64,
    /// The output's size (both eyes together for packed stereo).
    pub viewport: Viewport,
    pub out: PathBuf,
    pub latency_ms: f64,
    /// Every how many vsyncs to keep one for the quality check.
    pub sample_every: usize,
    /// How long to wait for the first frame before giving up.
    pub connect_timeout: Duration,
    /// Why `--heuristic auto` chose the heuristic, where it did.
    pub heuristic_why: Option<String>,
}

/// No frame came within the connect timeout.
#[derive(Debug, thiserror::Error)]
#[error("no frame from the server within {waited_s:.1} s")]
pub struct NoFrame {
    pub waited_s: f64,
    /// Vsyncs whose pose had no frustum, so nothing could be asked for.
    pub degenerate_poses: u64,
}

/// Where eye cameras come from.
pub enum Poses<'a> {
    /// `builtin:walk` around the volume, mono.
    Walk(Walk),
    /// A tracked (or scripted) head in front of a wall: off-axis stereo.
    Wall { wall: &'a Wall, head: &'a Head },
}

impl Poses<'_> {
    /// The eye cameras at `t` seconds, each `vp` large.
    pub fn cameras(&self, t: f64, vp: Viewport) -> Vec<Camera> {
        match self {
            Poses::Walk(w) => vec![w.camera(t, vp)],
            Poses::Wall { wall, head } => wall.eyes(&head.pose(t), vp).to_vec(),
        }
    }
}

/// How long before a vsync the clock stops sleeping and spins.
const SPIN: Duration = Duration::from_micros(1500);

/// The simulated vsync clock.
pub struct VsyncClock {
    start: Instant,
    period: Duration,
    pub tick: u64,
}

impl VsyncClock {
    pub fn new(hz: f64) -> Self {
        Self { start: Instant::now(), period: Duration::from_secs_f64(1.0 / hz), tick: 0 }
    }

    fn due(&self, k: u64) -> Duration {
        self.period.mul_f64(k as f64)
    }

    /// Sleeps until the current tick is due: to a little before it, then spins, since a
    /// sleeping thread on a busy machine wakes late by up to a few ms (a compositor's trick).
    pub fn wait(&self) {
        let due = self.start + self.due(self.tick);
        if let Some(d) = due.checked_duration_since(Instant::now()).and_then(|d| d.checked_sub(SPIN)) {
            std::thread::sleep(d);
        }
        while Instant::now() < due {
            std::hint::spin_loop();
        }
    }

    /// Presents: the next tick is the first one still ahead (past any the work overran).
    pub fn present(&mut self) {
        let since = self.start.elapsed();
        let next = (since.as_secs_f64() / self.period.as_secs_f64()).floor() as u64 + 1;
        self.tick = next.max(self.tick + 1);
    }

    pub fn elapsed(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct PMin {
    pub p50: f64,
    pub p5: f64,
    pub min: f64,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct PMax {
    pub p50: f64,
    pub p95: f64,
    pub max: f64,
}

/// `report.json` of a headless run: the display's statistics and the quality against ground
/// truth.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub mode: &'static str,
    /// The depth heuristic the frames carried, and why where `--heuristic auto` chose it.
    pub heuristic: &'static str,
    pub heuristic_why: Option<String>,
    /// What the server chose for the last sampled frame where asked to (`--layers auto`,
    /// `--depth-bits auto`), and why.
    pub frame_choices: Option<reprojection::FrameChoices>,
    pub vsync_hz: f64,
    pub server_fps: f64,
    pub display_fps: f64,
    pub latency_ms: f64,
    pub psnr_db: PMin,
    pub psnr_no_reprojection_db: PMin,
    pub holes_fraction: PMax,
    /// PSNR of what reaches the eye: holes count, as the background they show, over every
    /// pixel the truth or the image covers (`psnr_db` is rectified: filled pixels only).
    pub psnr_shown_db: PMin,
    /// Holes among the truth's covered pixels within [`BORDER_PX`] of the image edge (what a
    /// guard band saves), over the samples where the truth reaches that ring at all (NaN: none).
    pub border_holes_fraction: PMax,
    pub ssim: PMin,
    /// Each sample's time (ms) and displayed PSNR (dB), in order.
    pub psnr_over_time: Vec<[f64; 2]>,
    /// The server's render time per eye of the sampled frames, ms (p50), and the bytes per
    /// pair received (what a guard band or a normal buffer costs).
    pub render_ms_per_eye: f64,
    pub bytes_per_pair: f64,
    /// What the sampled frames carried, as the server chose it (`--layers`, `--depth-bits`):
    /// sampled frames per layer count and per depth bits.
    pub frames_by_layers: std::collections::BTreeMap<usize, usize>,
    pub frames_by_depth_bits: std::collections::BTreeMap<u8, usize>,
    /// Where the error comes from (each against real renders, never the frames judged).
    pub error_split: ErrorSplit,
    /// How the ground truth was rendered: as the server said its frames are (`None`: no
    /// truth, or a server that did not say, judged against this viewer's defaults).
    pub truth_look: Option<Look>,
    pub sampled_frames: usize,
    pub width: u32,
    pub height: u32,
    #[serde(flatten)]
    pub display: DisplayStats,
}

/// The displayed error split in two. `warp_of_truth_db`: the ground truth rendered at each
/// frame's own camera (lit as the frame is: deferred where it is), warped to the displayed
/// pose, against the ground truth there: what the
/// warp (and the view-dependence of the render, which no warp can follow) loses with a perfect
/// frame. `frame_db`: each frame as the display lights it at its own pose, against that ground
/// truth: what the frame lost before any warp (deferred lighting's one normal per pixel, say).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct ErrorSplit {
    pub warp_of_truth_db: PMin,
    pub frame_db: PMin,
}

enum Shown {
    Warped(Image),
    /// Reprojection off: the source as it arrived.
    Stale,
}

struct Sample {
    vsync: u64,
    eye: usize,
    cam: Camera,
    shown: Shown,
    src: EyeFrame,
    /// The transfer function shown, where a Flystick changed it.
    tf: Option<String>,
}

/// A sample's image at the output size and its holes, and the source shown stale.
struct Judged {
    vsync: u64,
    eye: usize,
    cam: Camera,
    shown: Vec<u8>,
    hole: Vec<bool>,
    stale: Vec<u8>,
    stale_hole: Vec<bool>,
    src: EyeFrame,
    tf: Option<String>,
}

/// The frame as it would look shown without reprojection: at its own pose, through the
/// displayed projection and viewport (a guard band cropped), lit at its own eye when deferred.
/// Points at an unchanged pose land each pixel on itself.
fn stale_image(rp: &mut Reprojector, f: &Frame25D, cam: &Camera) -> (Vec<u8>, Vec<bool>) {
    if f.normals.is_none() && f.viewport == cam.viewport && f.proj == cam.proj {
        return (f.color.clone(), (0..f.pixel_count()).map(|i| f.depth.is_hole(i)).collect());
    }
    let img = rp.reproject(f, &Camera { view: f.view, ..*cam }, Method::Points);
    (img.color.clone(), img.hole.clone())
}

fn judge(s: Sample, w: u32, h: u32, rp: &mut Reprojector) -> Judged {
    let f = s.src.frame();
    let (stale, stale_hole) = stale_image(rp, f, &s.cam);
    let (shown, hole) = match &s.shown {
        Shown::Warped(img) => upscale(img, w, h),
        Shown::Stale => (stale.clone(), stale_hole.clone()),
    };
    Judged { vsync: s.vsync, eye: s.eye, cam: s.cam, shown, hole, stale, stale_hole, src: s.src, tf: s.tf }
}

fn rectified_psnr_of(img: &Image, truth: &[u8]) -> f64 {
    rectified_psnr(&img.color, &img.hole, truth)
}

fn pmax(xs: &[f64]) -> PMax {
    let max = xs.iter().copied().fold(0.0, f64::max);
    PMax { p50: percentile(&mut xs.to_vec(), 0.5), p95: percentile(&mut xs.to_vec(), 0.95), max }
}

fn pmin(xs: &[f64]) -> PMin {
    let mut f: Vec<f64> = xs.iter().copied().filter(|p| p.is_finite()).collect();
    let min = f.iter().copied().fold(f64::INFINITY, f64::min);
    PMin { p50: percentile(&mut f.clone(), 0.5), p5: percentile(&mut f, 0.05), min }
}

/// The ground truth: the scene rendered here, with the transfer function shown when the
/// sample was taken (a Flystick may change it), and rendered as the judged frames are (their
/// server's [`Look`]), each opened once.
pub struct Truth {
    /// The catalog that renders a look (`None`: unknown; the viewer's own settings).
    catalog_for: Box<dyn Fn(Option<&Look>) -> Arc<dyn reprojection::Catalog> + Send + Sync>,
    /// How the judged frames are rendered, as far as known now.
    look_now: Box<dyn Fn() -> Option<Look> + Send + Sync>,
    scene: String,
    tf: String,
    /// The newest last; at most [`Truth::MAX_OPEN`], as each may hold its own copy of the
    /// volume and a server may change its look on every reconnection.
    opened: std::sync::Mutex<Vec<(String, Option<Look>, Arc<dyn FrameSource>)>>,
}

impl Truth {
    /// Sources kept open at once; the one used longest ago goes first.
    pub const MAX_OPEN: usize = 4;

    /// The truth from the server's own catalog (the demo's in-process servers).
    pub fn open(catalog: Arc<dyn reprojection::Catalog>, scene: &str, tf: &str) -> Result<Self> {
        let look = catalog.look();
        Self::following(move |_| catalog.clone(), move || look, scene, tf)
    }

    /// A truth that follows what a remote server says of its look (`view --volume`):
    /// `catalog_for` opens this machine's copy rendered that way. It opens the scene with `tf`
    /// now, so a bad scene fails before the run.
    pub fn following(
        catalog_for: impl Fn(Option<&Look>) -> Arc<dyn reprojection::Catalog> + Send + Sync + 'static,
        look_now: impl Fn() -> Option<Look> + Send + Sync + 'static,
        scene: &str,
        tf: &str,
    ) -> Result<Self> {
        let look = look_now();
        let first = catalog_for(look.as_ref()).open(scene, tf).map_err(anyhow::Error::msg)?;
        Ok(Self {
            catalog_for: Box::new(catalog_for),
            look_now: Box::new(look_now),
            scene: scene.into(),
            tf: tf.into(),
            opened: std::sync::Mutex::new(vec![(tf.into(), look, first)]),
        })
    }

    /// How the truth is rendered now: as the judged frames are, where their server said.
    pub fn look(&self) -> Option<Look> {
        (self.look_now)()
    }

    /// The truth for transfer function `tf` (`None`: the one it was opened with).
    pub fn source(&self, tf: Option<&str>) -> Result<Arc<dyn FrameSource>> {
        let tf = tf.unwrap_or(&self.tf);
        let look = self.look();
        let mut o = self.opened.lock().map_err(|_| anyhow::anyhow!("truth poisoned"))?;
        if let Some(k) = o.iter().position(|(t, l, _)| t == tf && *l == look) {
            let hit = o.remove(k);
            let s = hit.2.clone();
            o.push(hit);
            return Ok(s);
        }
        let s = (self.catalog_for)(look.as_ref()).open(&self.scene, tf).map_err(anyhow::Error::msg)?;
        if o.len() >= Self::MAX_OPEN {
            o.remove(0); // a sample still judging against it holds its own Arc
        }
        o.push((tf.to_string(), look, s.clone()));
        Ok(s)
    }
}

/// Runs the display core headless; writes `report.json`, `frames.jsonl` and PNGs to `o.out`.
pub fn run<E: EyeReprojector>(
    core: &mut DisplayCore<'_, E>,
    poses: &Poses<'_>,
    truth: Option<&Truth>,
    server_frames: impl Fn() -> u64,
    o: &HeadlessOptions,
) -> Result<Report> {
    let ticks = (o.seconds * o.vsync_hz).round() as u64;
    let period = Duration::from_secs_f64(1.0 / o.vsync_hz);
    let eye_vp = core.layout.eye_viewport(o.viewport);
    let clock_client = core.session.clients()[0];
    // Outside the measured run: until the first (matched) frame arrives.
    let first = Instant::now();
    let mut warm = 0.0;
    // The first frames are of the step playback starts at.
    core.session.step = core.levers.playback.map(|p| p.step_at(0.0));
    loop {
        let cams = poses.cameras(warm, eye_vp);
        if cams.iter().all(super::usable) {
            core.session.request(clock_client.now_ns(), &cams);
        } else {
            core.degenerate += 1;
        }
        if core.session.newest().is_some() {
            break;
        }
        if first.elapsed() >= o.connect_timeout {
            return Err(NoFrame { waited_s: first.elapsed().as_secs_f64(), degenerate_poses: core.degenerate }.into());
        }
        std::thread::sleep(period);
        warm += period.as_secs_f64();
    }
    core.warm_up(&poses.cameras(warm, eye_vp));
    let server0 = server_frames();
    let mut samples: Vec<Sample> = Vec::new();
    let max_samples = if core.layout.stereo() { 48 } else { 64 };
    let mut clock = VsyncClock::new(o.vsync_hz);
    let start_ns = clock_client.now_ns();
    while clock.tick < ticks {
        clock.wait();
        let k = clock.tick;
        let tick = Tick {
            vsync: k,
            t_ms: clock.due(k).as_secs_f64() * 1e3,
            due_ns: start_ns + clock.due(k).as_nanos() as u64,
        };
        let t = warm + k as f64 / o.vsync_hz;
        let cams = poses.cameras(t, eye_vp);
        if let Poses::Wall { head, wall } = poses {
            core.hand_input(&[head.flystick(t).map(Into::into)], wall.model.inverse(), tick.t_ms);
        }
        // Frame-sequential shows one eye per vsync: sample two in a row, so both eyes are judged.
        let every = o.sample_every.max(2) as u64;
        let sample = (k % every == 0 || (core.layout == Layout::FrameSequential && k % every == 1))
            && samples.len() < max_samples;
        let plan = match poses {
            Poses::Wall { wall, .. } => core.begin_remade(&tick, &cams, &|_, c, p| wall.predicted_camera(c, p)),
            Poses::Walk(_) => core.begin(&tick, &cams),
        };
        let mut harness = Duration::ZERO;
        if let Some(plan) = plan {
            for &e in plan.draw {
                // A sample keeps the image as warped (small when the level is) and the source
                // frame by reference: upscaling and the rest wait until after the run.
                let shown = match core.warp(&plan, e) {
                    Warped::Image(img) if sample => {
                        let t = Instant::now();
                        let kept = Image { color: img.color.clone(), hole: img.hole.clone(), depth: vec![], ..*img };
                        harness += t.elapsed();
                        Shown::Warped(kept)
                    }
                    Warped::Frame(_) if sample => Shown::Stale,
                    _ => continue,
                };
                let tf = (!core.hands.tfs.is_empty()).then(|| core.hands.tf().to_string());
                samples.push(Sample { vsync: k, eye: e, cam: plan.cams[e], shown, src: plan.frames[e].clone(), tf });
            }
        }
        // Keeping a sample is the harness's work, not the display's: the governor does not
        // count it (the vsync clock does).
        core.end_less(&tick, harness);
        clock.present();
    }
    let elapsed = clock.elapsed();
    let server_fps = (server_frames() - server0) as f64 / elapsed;
    std::fs::create_dir_all(&o.out)?;
    core.log.write_jsonl(&o.out.join("frames.jsonl"))?;

    // Quality against ground truth at the displayed pose.
    let (mut psnr, mut stale_psnr, mut holes) = (Vec::new(), Vec::new(), Vec::new());
    let (mut ssims, mut series, mut render_ms) = (Vec::new(), Vec::new(), Vec::new());
    let (mut shown_psnr, mut border_holes) = (Vec::new(), Vec::new());
    let (mut warp_of_truth, mut frame_db) = (Vec::new(), Vec::new());
    let (w, h) = (eye_vp.width(), eye_vp.height());
    // Judged with the display's own mesh threshold.
    let mut rp = Reprojector::new();
    rp.discontinuity = super::eye::DISPLAY_DISCONTINUITY;
    rp.slopes = core.levers.mesh_slopes;
    let samples: Vec<Judged> = samples.into_iter().map(|s| judge(s, w, h, &mut rp)).collect();
    let method = core.governor.level().method;
    let mid = samples.len() / 2;
    for (n, s) in samples.iter().enumerate() {
        let stale_ok = s.stale.len() == s.shown.len();
        if let Some(truth) = truth {
            let truth = truth.source(s.tf.as_deref())?;
            let heuristic = core.session.heuristic;
            // At the time step shown (a time-varying volume).
            let step = s.src.pair.step.unwrap_or(0);
            let render =
                |cam: &Camera, lighting| truth.render_step(step, cam, heuristic, lighting).map_err(anyhow::Error::msg);
            let gt = render(&s.cam, Lighting::Server)?;
            let f = s.src.frame();
            let own = render(&f.camera(), Lighting::Server)?;
            // A perfect frame is lit as the judged one is: a deferred frame's truth is deferred
            // too, and the warp lights it for the displayed eye.
            let perfect = match f.normals {
                Some(_) => &render(&f.camera(), Lighting::Display)?,
                None => &own,
            };
            warp_of_truth.push(rectified_psnr_of(rp.reproject(perfect, &s.cam, method), &gt.color));
            frame_db.push(rectified_psnr_of(rp.reproject(f, &f.camera(), Method::Points), &own.color));
            psnr.push(rectified_psnr(&s.shown, &s.hole, &gt.color));
            ssims.push(ssim(&s.shown, &gt.color, w as usize, h as usize));
            shown_psnr.push(psnr_masked(&s.shown, &gt.color, |i| !gt.depth.is_hole(i) || !s.hole[i]));
            series.push([s.vsync as f64 * 1e3 / o.vsync_hz, psnr[psnr.len() - 1]]);
            render_ms.push(s.src.pair.render_ms.get(s.src.index).copied().unwrap_or(f64::NAN));
            if stale_ok {
                stale_psnr.push(rectified_psnr(&s.stale, &s.stale_hole, &gt.color));
            }
            holes.push(hole_fraction(&s.hole, |i| !gt.depth.is_hole(i)));
            // What a guard band is for: holes within the border ring the truth covers.
            let (wu, hu) = (w as usize, h as usize);
            let ring = |i: usize| {
                let (x, y) = (i % wu, i / wu);
                x.min(wu - 1 - x).min(y).min(hu - 1 - y) < BORDER_PX
            };
            if (0..wu * hu).any(|i| ring(i) && !gt.depth.is_hole(i)) {
                border_holes.push(hole_fraction(&s.hole, |i| ring(i) && !gt.depth.is_hole(i)));
            }
            if n == mid && !core.layout.stereo() && stale_ok {
                // Reprojected | ground truth | no reprojection (the newest frame as it arrived).
                let (wu, hu) = (w as usize, h as usize);
                let mut strip = vec![0u8; wu * 3 * hu * 4];
                for row in 0..hu {
                    for (j, img) in [&s.shown, &gt.color, &s.stale].into_iter().enumerate() {
                        let dst = (row * wu * 3 + j * wu) * 4;
                        strip[dst..dst + wu * 4].copy_from_slice(&img[row * wu * 4..(row + 1) * wu * 4]);
                    }
                }
                write_rgba_png(&o.out.join("strip.png"), w * 3, h, &strip)?;
            }
        }
        if !core.layout.stereo() && (n < 3 || n == mid) {
            write_rgba_png(&o.out.join(format!("frame-{:05}.png", s.vsync)), w, h, &s.shown)?;
        }
    }
    if core.layout.stereo() {
        write_stereo_pngs(&samples, core.layout, w, h, o)?;
    }
    let display = core.stats();
    let report = Report {
        mode: if core.layout.stereo() { "powerwall" } else { "headless" },
        heuristic: core.session.heuristic.name(),
        heuristic_why: o.heuristic_why.clone(),
        frame_choices: samples.iter().rev().find_map(|s| s.src.frame().why.clone()),
        vsync_hz: o.vsync_hz,
        server_fps,
        display_fps: display.displayed_frames as f64 / elapsed,
        latency_ms: o.latency_ms,
        psnr_db: pmin(&psnr),
        psnr_no_reprojection_db: pmin(&stale_psnr),
        error_split: ErrorSplit { warp_of_truth_db: pmin(&warp_of_truth), frame_db: pmin(&frame_db) },
        truth_look: truth.and_then(Truth::look),
        holes_fraction: pmax(&holes),
        border_holes_fraction: pmax(&border_holes),
        ssim: pmin(&ssims),
        psnr_shown_db: pmin(&shown_psnr),
        psnr_over_time: series,
        render_ms_per_eye: percentile(&mut render_ms, 0.5),
        bytes_per_pair: {
            use std::sync::atomic::Ordering::Relaxed;
            let cs = core.session.clients();
            let bytes: u64 = cs.iter().map(|c| c.stats().bytes_received.load(Relaxed)).sum();
            let pairs: u64 = cs.iter().map(|c| c.stats().pairs_received.load(Relaxed)).sum();
            bytes as f64 / pairs.max(1) as f64
        },
        frames_by_layers: samples.iter().fold(Default::default(), |mut m, s| {
            *m.entry(s.src.frame().layers.len().max(1)).or_default() += 1;
            m
        }),
        frames_by_depth_bits: samples.iter().fold(Default::default(), |mut m, s| {
            *m.entry(s.src.frame().depth.precision().bits()).or_default() += 1;
            m
        }),
        sampled_frames: samples.len(),
        width: o.viewport.width(),
        height: o.viewport.height(),
        display,
    };
    crate::output::write_serialized(&o.out.join("report.json"), &report)?;
    Ok(report)
}

/// left.png, right.png and the packed image of one stereo vsync from the second half.
fn write_stereo_pngs(samples: &[Judged], layout: Layout, w: u32, h: u32, o: &HeadlessOptions) -> Result<()> {
    let half = samples.iter().map(|s| s.vsync).max().unwrap_or(0) / 2;
    let pick =
        |e: usize| samples.iter().find(|s| s.eye == e && s.vsync >= half).or(samples.iter().find(|s| s.eye == e));
    let (Some(l), Some(r)) = (pick(0), pick(1)) else { return Ok(()) };
    write_rgba_png(&o.out.join("left.png"), w, h, &l.shown)?;
    write_rgba_png(&o.out.join("right.png"), w, h, &r.shown)?;
    let (wu, hu) = (w as usize, h as usize);
    let packed: Vec<u8> = match layout {
        Layout::TopBottom => l.shown.iter().chain(&r.shown).copied().collect(),
        _ => (0..hu)
            .flat_map(|row| {
                l.shown[row * wu * 4..(row + 1) * wu * 4].iter().chain(&r.shown[row * wu * 4..(row + 1) * wu * 4])
            })
            .copied()
            .collect(),
    };
    let (pw, ph) = if layout == Layout::TopBottom { (w, 2 * h) } else { (2 * w, h) };
    write_rgba_png(&o.out.join("packed.png"), pw, ph, &packed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use render_backend::catalog::VolumeCatalog;
    use render_backend::{BackendKind, RenderSettings};
    use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering};

    /// A server that says a new look on every reconnection makes the truth open a source per
    /// look, but it keeps no more than `MAX_OPEN` of them; the look in use stays open, so
    /// asking again opens nothing.
    #[test]
    fn the_truth_keeps_a_bounded_number_of_looks_open() {
        let (opens, k) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicU32::new(0)));
        let counted = opens.clone();
        let catalog_for = move |look: Option<&Look>| -> Arc<dyn reprojection::Catalog> {
            counted.fetch_add(1, Ordering::Relaxed);
            let settings = look.map_or(RenderSettings::default(), |l| RenderSettings::default().with_look(l));
            let cpu = BackendKind::Cpu(Default::default());
            Arc::new(VolumeCatalog::new(vec!["builtin:sphere:16".into()], None, "iso".into(), settings, cpu))
        };
        let said = k.clone();
        let look_now = move || {
            let mut l = RenderSettings::default().look();
            l.step_voxels = 0.25 + 0.125 * said.load(Ordering::Relaxed) as f32;
            Some(l)
        };
        let truth = Truth::following(catalog_for, look_now, "builtin:sphere:16", "iso").unwrap();
        for step in 0..12 {
            k.store(step, Ordering::Relaxed);
            truth.source(None).unwrap();
            truth.source(Some("ramp")).unwrap();
            assert!(truth.opened.lock().unwrap().len() <= Truth::MAX_OPEN, "look {step}");
        }
        let before = opens.load(Ordering::Relaxed);
        assert_eq!(before, 1 + 2 * 12 - 1, "one open per (tf, look), the first look's iso opened at start");
        truth.source(None).unwrap();
        truth.source(Some("ramp")).unwrap();
        assert_eq!(opens.load(Ordering::Relaxed), before, "the look in use stays open");
    }
}
