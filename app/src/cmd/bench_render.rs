//! `voxwarp bench render`: the thesis's timing protocol (5.4).
//!
//! A view-all camera at 1920×1080; the volume turns in 2° steps, 90 times about each principal
//! axis, with a slight seeded random deviation: 270 views. The whole pass runs once as a
//! warm-up, then is timed. `--frames` takes fewer views, spread over the three axes.

use super::common::{with_threads, SceneArgs};
use super::demo::OnOff;
use crate::machine;
use crate::output::{markdown_table, median_p99, write_json};
use anyhow::Result;
use glam::{DMat4, DVec3};
use indicatif::{ProgressBar, ProgressStyle};
use render_backend::cpu::{CpuConfig, Scheduler, SimdPath, TileSize};
use render_backend::{BackendKind, Interp, RenderSettings, Renderer};
use reprojection::{Camera, Viewport};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub scene: SceneArgs,
    #[arg(long, default_value_t = 1920)]
    pub width: u32,
    #[arg(long, default_value_t = 1080)]
    pub height: u32,
    /// Views per pass (the protocol's 270 by default).
    #[arg(long, default_value_t = 270)]
    pub frames: usize,
    /// Views for the reference ray caster, which is slow.
    #[arg(long, default_value_t = 3)]
    pub reference_frames: usize,
    /// Reconstruction filters, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "nearest,trilinear")]
    pub interp: Vec<Interp>,
    /// SIMD paths, comma-separated, or all (every path this CPU runs).
    #[arg(long, value_delimiter = ',', default_value = "all")]
    pub simd: Vec<super::common::OrAll<SimdPath>>,
    /// Thread counts, comma-separated (1 to 256); default 1 up to the core count.
    #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u16).range(1..=256))]
    pub threads: Option<Vec<u16>>,
    /// Schedulers, comma-separated: rayon, pinned.
    #[arg(long, value_delimiter = ',', default_value = "rayon")]
    pub schedulers: Vec<Scheduler>,
    #[arg(long, default_value = "16x16")]
    pub tile: String,
    /// Turn off empty-space skipping.
    #[arg(long)]
    pub no_skip: bool,
    /// Skip empty space one macro cell at a time only, without the min/max tree's coarse
    /// level (cpu backend; to measure what the tree buys).
    #[arg(long)]
    pub no_skip_tree: bool,
    /// Packet lanes that take the tile's next pixel when their ray ends (cpu backend; `on`,
    /// `off`, or `off,on` to compare them in one run; see `render --lane-refill`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "off")]
    pub lane_refill: Vec<super::demo::OnOff>,
    /// u8 volumes of up to 2 Mi voxels also held with each voxel's 2×2×2 neighbourhood in one
    /// word, one 8-byte read a lane for a trilinear sample (cpu backend; `off,on` compares them; the
    /// image is the same).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "on")]
    pub cubes: Vec<super::demo::OnOff>,
    /// Skip the reference ray caster.
    #[arg(long)]
    pub no_reference: bool,
    /// Which backends: all (reference and cpu), reference, cpu or gpu (wgpu compute; the GPU
    /// pass is timed with timestamp queries where the adapter has them).
    #[arg(long, default_value = "all")]
    pub backend: String,
    /// Ray-casting step in voxels (opacities are corrected for it).
    #[arg(long, default_value_t = 1.0)]
    pub step: f64,
    /// Early ray termination at this accumulated opacity (the thesis protocol uses 0.95).
    #[arg(long, default_value_t = 0.99)]
    pub termination: f64,
    /// Pre-integrated transfer function (see `render --preintegrated`); the table's build time is
    /// the classify time.
    #[arg(long)]
    pub preintegrated: bool,
    /// Multi-layer frames (see `render --layers`): 1..8 or auto; each frame's time includes the
    /// probe that places its slabs.
    #[arg(long, default_value = "1")]
    pub layers: render_backend::LayerCount,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// The protocol's views: (axis, angle) with a seeded ±0.5° deviation, axes x, y, z in turn.
pub(crate) fn views(n: usize) -> Vec<DMat4> {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut jitter = || {
        // splitmix64: a deterministic deviation, the same on every run.
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) as f64 / u64::MAX as f64 - 0.5) * 1f64.to_radians()
    };
    let per_axis = n.div_ceil(3).max(1);
    let step = 180.0 / per_axis as f64; // 2° for the full 90 views per axis
    (0..n)
        .map(|i| {
            let axis = [DVec3::X, DVec3::Y, DVec3::Z][i / per_axis % 3];
            let angle = ((i % per_axis) as f64 * step).to_radians() + jitter();
            DMat4::from_axis_angle(axis, angle)
        })
        .collect()
}

struct Row {
    backend: &'static str,
    simd: String,
    scheduler: &'static str,
    /// The cpu backend's lanes refill (None: not the cpu backend).
    refill: Option<bool>,
    /// The cpu backend samples the voxel cubes (None: not the cpu backend).
    cubes: Option<bool>,
    threads: usize,
    interp: &'static str,
    frames: usize,
    mean: f64,
    median: f64,
    samples_per_s: f64,
    covered: f64,
    /// The cpu packets' lanes busy over their march ([`render_backend::RenderStats::lane_occupancy`]).
    occupancy: Option<f64>,
    /// Median of the GPU pass alone (timestamp queries).
    gpu_median: Option<f64>,
}

pub fn run(a: Args) -> Result<()> {
    anyhow::ensure!(a.frames >= 1 && a.width >= 16 && a.height >= 16, "--frames ≥ 1 and a size of at least 16x16");
    anyhow::ensure!(a.step.is_finite() && a.step > 0.0 && a.step <= 64.0, "--step {} must be in (0, 64]", a.step);
    anyhow::ensure!(a.termination > 0.0 && a.termination <= 1.0, "--termination {} must be in (0, 1]", a.termination);
    let (vol, tf) = a.scene.load()?;
    let vol = std::sync::Arc::new(vol);
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads: Vec<usize> = match &a.threads {
        Some(t) => t.iter().map(|&t| t as usize).collect(),
        None => (1..=cores).collect(),
    };
    let paths = super::common::OrAll::expand(&a.simd, || SimdPath::ALL.into_iter().filter(|p| p.supported()).collect());
    // A path this CPU lacks would fall back to scalar under the wrong name: leave it out.
    for p in paths.iter().filter(|p| !p.supported()) {
        eprintln!("skipping SIMD path {}: this CPU lacks it", p.name());
    }
    let paths: Vec<SimdPath> = paths.into_iter().filter(|p| p.supported()).collect();
    anyhow::ensure!(!paths.is_empty(), "--simd: this CPU supports none of these paths");
    let (interps, schedulers) = (&a.interp, &a.schedulers);
    let (tw, th) = super::common::parse_size(&a.tile)?;
    let vp = Viewport::new(a.width, a.height);
    let base = Camera::orbit(vol.bounding_radius(), 0.0, 0.0, 0.0, 1.0, 45.0, vp);
    let all_views = views(a.frames);

    let which = a.backend.as_str();
    anyhow::ensure!(
        matches!(which, "all" | "reference" | "cpu" | "gpu"),
        "--backend {which}: expected all, reference, cpu or gpu"
    );
    let gpu = if which == "gpu" {
        let ctx = reprojection::gpu::GpuContext::new()?;
        eprintln!("GPU: {}", ctx.describe());
        Some(ctx)
    } else {
        None
    };
    let mut configs: Vec<(BackendKind, usize, Interp, &'static str)> = Vec::new();
    for &interp in interps {
        if let Some(ctx) = &gpu {
            let cfg = render_backend::gpu::GpuConfig { empty_space_skipping: !a.no_skip };
            configs.push((BackendKind::Gpu(Box::new(ctx.clone()), cfg), 1, interp, "-"));
            continue;
        }
        if !a.no_reference && which != "cpu" {
            configs.push((BackendKind::Reference, 1, interp, "-"));
        }
        if which == "reference" {
            continue;
        }
        for &simd in &paths {
            for &sched in schedulers {
                let runs = threads.iter().flat_map(|t| a.lane_refill.iter().map(move |r| (t, r)));
                for ((&t, &refill), &cubes) in runs.flat_map(|tr| a.cubes.iter().map(move |c| (tr, c))) {
                    let cfg = CpuConfig {
                        simd,
                        threads: t,
                        tile: TileSize { w: tw as usize, h: th as usize },
                        scheduler: sched,
                        empty_space_skipping: !a.no_skip,
                        skip_tree: !a.no_skip_tree,
                        lane_refill: refill == OnOff::On,
                        cubes: cubes == OnOff::On,
                    };
                    configs.push((
                        BackendKind::Cpu(cfg),
                        t,
                        interp,
                        if sched == Scheduler::Rayon { "rayon" } else { "pinned" },
                    ));
                }
            }
        }
    }
    let total: usize = configs
        .iter()
        .map(|c| 2 * if matches!(c.0, BackendKind::Reference) { a.reference_frames.min(a.frames) } else { a.frames })
        .sum();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames, {eta} left")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut rows = Vec::new();
    let mut classify_ms = None;
    let mut resident = None;
    let mut cubes_built = None;
    for (kind, t, interp, sched) in configs {
        let settings = RenderSettings {
            interp,
            step_voxels: a.step as f32,
            early_termination: a.termination as f32,
            preintegrated: a.preintegrated,
            layers: a.layers,
            ..RenderSettings::default()
        };
        let n = if matches!(kind, BackendKind::Reference) { a.reference_frames.min(a.frames) } else { a.frames };
        let renderer = Renderer::new(vol.clone(), &tf, settings, kind)?;
        if let Some(c) = renderer.cpu() {
            classify_ms.get_or_insert((
                c.grid_build_ms,
                c.classify_ms,
                c.empty_fraction(),
                c.grid().map_or(0.0, |g| g.coarse_empty_fraction()),
            ));
            resident.get_or_insert(c.resident_bytes());
        }
        let cams: Vec<Camera> = all_views.iter().take(n).map(|r| Camera { view: base.view * *r, ..base }).collect();
        let refill = renderer.cpu().map(|c| c.config().lane_refill);
        let cubes = renderer.cpu().map(|c| c.cubes_bytes() > 0);
        if let Some(c) = renderer.cpu().filter(|c| c.cubes_bytes() > 0) {
            cubes_built.get_or_insert((c.cubes_bytes(), c.cubes_build_ms));
        }
        let (times, gpu_times, samples, covered, lanes) = with_threads(t, || -> Result<_> {
            for c in &cams {
                std::hint::black_box(renderer.render(c)?);
                bar.inc(1);
            }
            let (mut times, mut gpu_times, mut samples, mut covered) = (Vec::new(), Vec::new(), 0u64, 0.0);
            let mut lanes = render_backend::RenderStats::default();
            for c in &cams {
                let start = Instant::now();
                let out = match renderer.gpu() {
                    Some(g) => {
                        let (out, timing) = g.render_timed(c, renderer.settings())?;
                        gpu_times.extend(timing.gpu_ms);
                        out
                    }
                    None => renderer.render(c)?,
                };
                times.push(start.elapsed().as_secs_f64() * 1e3);
                samples += out.stats.samples;
                covered += out.stats.covered_fraction(out.frame.pixel_count());
                lanes.add(&out.stats);
                bar.inc(1);
            }
            Ok((times, gpu_times, samples, covered / cams.len() as f64, lanes))
        })??;
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        let median = median_p99(&mut times.clone()).0;
        rows.push(Row {
            backend: renderer.backend_name(),
            simd: renderer.simd_name(),
            scheduler: sched,
            refill,
            cubes,
            threads: t,
            interp: if interp == Interp::Nearest { "nearest" } else { "trilinear" },
            frames: n,
            mean,
            median,
            samples_per_s: samples as f64 / (mean * 1e-3 * n as f64),
            covered,
            occupancy: lanes.lane_occupancy(),
            gpu_median: (!gpu_times.is_empty()).then(|| median_p99(&mut gpu_times.clone()).0),
        });
    }
    bar.finish_and_clear();
    report(&a, &vol.name, &rows, classify_ms, resident, cubes_built, vol.voxel_bytes())
}

fn report(
    a: &Args,
    volume: &str,
    rows: &[Row],
    classify: Option<(f64, f64, f64, f64)>,
    resident: Option<usize>,
    cubes: Option<(usize, f64)>,
    voxel_bytes: usize,
) -> Result<()> {
    // Parallel efficiency: t(1 thread) / (n · t(n)) for the same backend, path, scheduler, filter.
    let efficiency = |r: &Row| {
        if r.backend == "gpu" {
            return None;
        }
        rows.iter()
            .find(|o| {
                o.threads == 1
                    && o.backend == r.backend
                    && o.simd == r.simd
                    && o.scheduler == r.scheduler
                    && o.refill == r.refill
                    && o.cubes == r.cubes
                    && o.interp == r.interp
            })
            .map(|one| one.mean / (r.threads as f64 * r.mean))
    };
    let reference =
        |r: &Row| rows.iter().find(|o| o.backend == "reference" && o.interp == r.interp).map(|o| o.mean / r.mean);
    let table: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.backend.into(),
                r.simd.clone(),
                r.scheduler.into(),
                r.refill.map_or("-".into(), |on| if on { "refill" } else { "whole" }.to_string()),
                r.cubes.map_or("-".into(), |on| if on { "cubes" } else { "plain" }.to_string()),
                r.threads.to_string(),
                r.interp.into(),
                r.frames.to_string(),
                format!("{:.1}", r.mean),
                format!("{:.1}", r.median),
                r.gpu_median.map_or("-".into(), |g| format!("{g:.2}")),
                format!("{:.1}", 1e3 / r.mean),
                format!("{:.0}", r.samples_per_s / 1e6),
                format!("{:.1}", r.covered * 100.0),
                r.occupancy.map_or("-".into(), |o| format!("{:.1}", o * 100.0)),
                efficiency(r).map_or("-".into(), |e| format!("{e:.2}")),
                reference(r).map_or("-".into(), |x| format!("{x:.1}")),
            ]
        })
        .collect();
    let layers = if a.layers.max() > 1 { format!(", {} layers", a.layers) } else { String::new() };
    println!("## Render timing: {volume}, {}x{}{layers}\n", a.width, a.height);
    println!(
        "{}",
        markdown_table(
            &[
                "backend",
                "simd",
                "scheduler",
                "lanes",
                "voxels",
                "threads",
                "interp",
                "frames",
                "ms mean",
                "ms median",
                "GPU pass ms",
                "fps",
                "Msamples/s",
                "covered %",
                "lanes busy %",
                "parallel eff.",
                "× reference"
            ],
            &table
        )
    );
    if let Some((build, cls, empty, coarse)) = classify {
        println!(
            "empty-space grid: built in {build:.1} ms; rebuilt for a transfer function in {cls:.2} ms; {:.1}% of cells \
             empty, {:.1}% in empty coarse cells",
            empty * 100.0,
            coarse * 100.0
        );
    }
    if let Some((bytes, ms)) = cubes {
        println!("voxel cubes: {bytes} B, built in {ms:.1} ms");
    }
    if let Some(b) = resident {
        println!(
            "cpu backend memory beyond the voxels: {b} B ({:.2}x the voxel bytes in all)",
            (voxel_bytes + b) as f64 / voxel_bytes as f64
        );
    }
    if let Some(p) = &a.json {
        let runs: Vec<_> = rows
            .iter()
            .map(|r| {
                json!({
                    "backend": r.backend, "simd": r.simd, "scheduler": r.scheduler, "threads": r.threads, "interp": r.interp,
                    "lane_refill": r.refill, "lane_occupancy": r.occupancy, "voxel_cubes": r.cubes,
                    "volume": volume, "width": a.width, "height": a.height, "frames": r.frames,
                    "ms_per_frame_mean": r.mean, "ms_per_frame_median": r.median,
                    "samples_per_second": r.samples_per_s, "covered_fraction": r.covered,
                    "parallel_efficiency": efficiency(r), "speedup_vs_reference": reference(r),
                    "gpu_pass_ms_median": r.gpu_median, "step": a.step, "termination": a.termination,
                    "layers": a.layers.to_string(),
                })
            })
            .collect();
        write_json(
            p,
            &json!({
                "runs": runs,
                "grid_build_ms": classify.map(|c| c.0), "grid_classify_ms": classify.map(|c| c.1),
                "grid_empty_fraction": classify.map(|c| c.2),
                "grid_coarse_empty_fraction": classify.map(|c| c.3),
                "resident_bytes": resident, "voxel_bytes": voxel_bytes,
                "cubes_bytes": cubes.map(|c| c.0), "cubes_build_ms": cubes.map(|c| c.1),
                "machine": machine::machine(), "version": machine::VERSION,
            }),
        )?;
    }
    Ok(())
}
