//! The display client: every vsync it takes the newest 2.5D frame (never waiting for one),
//! reprojects it to the current camera and presents it.
//!
//! Headless mode runs the same loop against a simulated vsync clock: tick k is due at k/Hz after
//! the start, a tick whose work ends after the next one is due is a missed vsync, and frame ages
//! are measured against the tick's due time. Sampled ticks keep their pose and image; after the
//! run they are compared with a fresh rendering of that pose.

pub mod path;
pub mod powerwall;
pub mod tracker;
pub mod window;
pub mod xr;

use crate::machine;
use crate::output::{median_p99, percentile, write_json, write_rgba_png};
use anyhow::Result;
use net::client::Client;
use path::Walk;
use reprojection::metrics::{hole_fraction, rectified_psnr};
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, FrameSource, Viewport};
use serde_json::json;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

pub struct HeadlessOptions {
    pub vsync_hz: f64,
    pub seconds: f64,
    pub viewport: Viewport,
    pub method: Method,
    pub reproject: bool,
    pub out: PathBuf,
    pub latency_ms: f64,
    /// Every how many displayed frames to keep one for the quality check.
    pub sample_every: usize,
    /// Threads of the display's own pool, so reprojection never queues behind rendering.
    pub display_threads: usize,
}

struct Sample {
    tick: usize,
    camera: Camera,
    shown: Vec<u8>,
    hole: Vec<bool>,
    stale: Vec<u8>,
}

/// The simulated vsync clock: tick k is due at start + k·period. A tick whose work ends after
/// the next one was due missed the vsyncs in between, which show the previous image again.
pub(crate) struct VsyncClock {
    start: Instant,
    period: Duration,
    pub tick: usize,
    pub missed: usize,
}

impl VsyncClock {
    pub fn new(hz: f64) -> Self {
        Self { start: Instant::now(), period: Duration::from_secs_f64(1.0 / hz), tick: 0, missed: 0 }
    }

    /// Sleeps until the current tick is due.
    pub fn wait(&self) {
        if let Some(d) = (self.start + self.period * self.tick as u32).checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }

    /// When the current tick is due, after the start.
    pub fn offset(&self) -> Duration {
        self.period * self.tick as u32
    }

    /// Presents: moves to the next tick, past any the work overran.
    pub fn end_tick(&mut self) {
        let next_due = self.start + self.period * (self.tick as u32 + 1);
        self.tick += 1;
        let end = Instant::now();
        if end > next_due {
            let late = ((end - next_due).as_secs_f64() / self.period.as_secs_f64()).ceil() as usize;
            self.missed += late;
            self.tick += late;
        }
    }

    pub fn elapsed(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

pub struct HeadlessReport {
    pub json: serde_json::Value,
}

/// Runs the display loop on `rt` against `client`; `truth` renders ground truth afterwards.
pub fn run_headless(
    client: &Client,
    walk: Walk,
    truth: Option<&dyn FrameSource>,
    heuristic: reprojection::DepthHeuristic,
    server_frames: impl Fn() -> u64,
    o: &HeadlessOptions,
) -> Result<HeadlessReport> {
    let period = Duration::from_secs_f64(1.0 / o.vsync_hz);
    let ticks = (o.seconds * o.vsync_hz).round() as usize;
    let mut rp = Reprojector::new();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(o.display_threads.max(1))
        .thread_name(|i| format!("display-{i}"))
        .build()?;
    let (mut displayed, mut ages, mut samples) = (0usize, Vec::with_capacity(ticks), Vec::new());
    let vp = o.viewport;
    // Wait (outside the measured run) until the first frame arrives.
    let first = Instant::now();
    let mut warm = 0.0;
    while client.slot().latest().is_none() {
        anyhow::ensure!(first.elapsed() < Duration::from_secs(60), "no frame from the server within 60 s");
        client.request(request(client.now_ns(), &walk.camera(warm, vp), heuristic));
        std::thread::sleep(period);
        warm += period.as_secs_f64();
    }
    let server0 = server_frames();
    let mut clock = VsyncClock::new(o.vsync_hz);
    let start_ns = client.now_ns();
    while clock.tick < ticks {
        clock.wait();
        let k = clock.tick;
        let t = warm + k as f64 / o.vsync_hz;
        let cam = walk.camera(t, vp);
        let due_ns = start_ns + clock.offset().as_nanos() as u64;
        client.request(request(due_ns, &cam, heuristic));
        let pair = client.slot().latest().expect("a frame arrived before the run");
        let frame = &pair.eyes[0];
        ages.push(due_ns.saturating_sub(pair.timestamp_ns) as f64 * 1e-6);
        let (shown, hole): (&[u8], Option<&[bool]>) = if o.reproject {
            let img = pool.install(|| rp.reproject(frame, &cam, o.method));
            (&img.color, Some(&img.hole))
        } else {
            (&frame.color, None)
        };
        displayed += 1;
        if k % o.sample_every == 0 && samples.len() < 64 {
            let hole = hole
                .map(|h| h.to_vec())
                .unwrap_or_else(|| (0..frame.pixel_count()).map(|i| frame.depth.is_hole(i)).collect());
            samples.push(Sample { tick: k, camera: cam, shown: shown.to_vec(), hole, stale: frame.color.clone() });
        }
        // Present: the image is complete.
        clock.end_tick();
    }
    let (elapsed, missed) = (clock.elapsed(), clock.missed);
    let server_fps = (server_frames() - server0) as f64 / elapsed;

    // Quality against ground truth, after the run so it cannot disturb the loop.
    let (mut psnr, mut holes) = (Vec::new(), Vec::new());
    std::fs::create_dir_all(&o.out)?;
    for (n, s) in samples.iter().enumerate() {
        let Some(truth) = truth else {
            if n < 3 {
                write_rgba_png(&o.out.join(format!("frame-{:05}.png", s.tick)), vp.width(), vp.height(), &s.shown)?;
            }
            continue;
        };
        let gt = truth.render_frame(&s.camera, heuristic).map_err(anyhow::Error::msg)?;
        psnr.push(rectified_psnr(&s.shown, &s.hole, &gt.color));
        holes.push(hole_fraction(&s.hole, |i| !gt.depth.is_hole(i)));
        if n < 3 || n == samples.len() / 2 {
            write_rgba_png(&o.out.join(format!("frame-{:05}.png", s.tick)), vp.width(), vp.height(), &s.shown)?;
        }
        if n == samples.len() / 2 {
            // Reprojected | ground truth | no reprojection (the newest frame as it arrived).
            let (w, h) = (vp.width() as usize, vp.height() as usize);
            let mut strip = vec![0u8; w * 3 * h * 4];
            for row in 0..h {
                for (j, img) in [&s.shown, &gt.color, &s.stale].into_iter().enumerate() {
                    let dst = (row * w * 3 + j * w) * 4;
                    strip[dst..dst + w * 4].copy_from_slice(&img[row * w * 4..(row + 1) * w * 4]);
                }
            }
            write_rgba_png(&o.out.join("strip.png"), (w * 3) as u32, h as u32, &strip)?;
        }
    }
    let psnr_finite: Vec<f64> = psnr.iter().copied().filter(|p| p.is_finite()).collect();
    let json = json!({
        "displayed_frames": displayed,
        "missed_vsyncs": missed,
        "vsync_hz": o.vsync_hz,
        "frame_age_ms": {"p50": percentile(&mut ages.clone(), 0.5), "p95": percentile(&mut ages.clone(), 0.95), "p99": percentile(&mut ages, 0.99)},
        "server_fps": server_fps,
        "display_fps": displayed as f64 / elapsed,
        "latency_ms": o.latency_ms,
        "psnr_db": {"p50": median_p99(&mut psnr_finite.clone()).0, "min": psnr_finite.iter().copied().fold(f64::INFINITY, f64::min)},
        "holes_fraction": {"p50": median_p99(&mut holes.clone()).0, "max": holes.iter().copied().fold(0.0, f64::max)},
        "reprojection": if o.reproject { o.method.name() } else { "none" },
        "sampled_frames": samples.len(),
        "width": vp.width(), "height": vp.height(),
        "pairs_received": client.stats().pairs_received.load(Ordering::Relaxed),
        "machine": machine::machine(), "version": machine::VERSION,
    });
    write_json(&o.out.join("report.json"), &json)?;
    Ok(HeadlessReport { json })
}

pub(crate) fn request(ts: u64, cam: &Camera, heuristic: reprojection::DepthHeuristic) -> net::wire::RenderRequest {
    net::wire::RenderRequest {
        timestamp_ns: ts,
        eyes: vec![net::wire::EyeView {
            eye: reprojection::Eye::Mono,
            view: cam.view,
            proj: cam.proj,
            viewport: cam.viewport,
        }],
        heuristic,
    }
}
