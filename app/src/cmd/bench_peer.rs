//! `voxwarp bench peer`: voxwarp's CPU ray caster against VTK's
//! `vtkFixedPointVolumeRayCastMapper` (ParaView's CPU path) on the same scene, in one run.
//!
//! voxwarp exports the volume (raw, as stored), its transfer function and the protocol's views;
//! `scripts/peer_vtk.py` renders them with VTK and writes its times and images; voxwarp renders
//! the same views and prints both, with the PSNR between the two images of each view. Held
//! equal: the image size, the thread count, the step (VTK's sample distance is the step in
//! world units), the opacity per sample (VTK's scalar opacity unit distance is one voxel step,
//! the length voxwarp's transfer function opacities hold for), trilinear samples, no shading,
//! a black background, and the views (view-all distance, 45° vertical field of view, the
//! protocol's orbits).

use super::bench_render::views;
use super::common::{with_threads, SceneArgs};
use crate::machine::machine;
use crate::output::{markdown_table, median_p99, write_json};
use anyhow::{Context, Result};
use glam::DVec4;
use render_backend::cpu::{CpuConfig, Scheduler, SimdPath, TileSize};
use render_backend::{BackendKind, RenderSettings, Renderer, VoxelData};
use reprojection::{metrics, Camera, Viewport};
use serde::{Deserialize, Serialize};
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
    /// Views (the protocol's orbits about x, y and z).
    #[arg(long, default_value_t = 30)]
    pub frames: usize,
    /// Threads, for both renderers.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Step in voxels, for both renderers.
    #[arg(long, default_value_t = 1.0)]
    pub step: f64,
    /// voxwarp's early ray termination (VTK's fixed-point mapper stops at its own, fixed level).
    #[arg(long, default_value_t = 0.99)]
    pub termination: f64,
    /// The Python that has `vtk` installed (scripts/peer-bench.sh makes a venv).
    #[arg(long, default_value = "python3")]
    pub python: PathBuf,
    #[arg(long, default_value = "scripts/peer_vtk.py")]
    pub vtk_script: PathBuf,
    /// Where the scene and both renderers' images go.
    #[arg(long, default_value = "out/peer")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// What `scripts/peer_vtk.py` reads (keep in sync with it).
#[derive(Serialize)]
struct PeerScene {
    raw: &'static str,
    scalar: &'static str,
    dims: [usize; 3],
    spacing: [f64; 3],
    origin: [f64; 3],
    /// (raw value, r, g, b, opacity per voxel step), over the normalized range.
    tf: Vec<[f64; 5]>,
    opacity_unit_distance: f64,
    sample_distance: f64,
    width: u32,
    height: u32,
    threads: usize,
    views: Vec<PeerView>,
}

#[derive(Serialize)]
struct PeerView {
    position: [f64; 3],
    focal_point: [f64; 3],
    view_up: [f64; 3],
    view_angle_deg: f64,
}

/// What `scripts/peer_vtk.py` writes.
#[derive(Deserialize)]
struct VtkReport {
    vtk_version: String,
    window: String,
    threads: usize,
    views: Vec<VtkView>,
}

#[derive(Deserialize)]
struct VtkView {
    mapper_ms: f64,
    wall_ms: f64,
}

#[derive(Serialize)]
struct Row {
    renderer: String,
    threads: usize,
    ms_mean: f64,
    ms_median: f64,
    fps: f64,
    speedup_over_vtk: f64,
}

#[derive(Serialize)]
struct Report {
    machine: crate::machine::Machine,
    volume: String,
    tf: String,
    width: u32,
    height: u32,
    views: usize,
    step_voxels: f64,
    vtk_version: String,
    vtk_window: String,
    rows: Vec<Row>,
    /// voxwarp's image against VTK's, per view (RGB over black).
    psnr_db: Vec<f64>,
    psnr_mean_db: f64,
    psnr_min_db: f64,
}

/// A camera as VTK places it: eye, a point ahead, up, vertical field of view.
fn vtk_view(c: &Camera, fovy_deg: f64) -> PeerView {
    let world_from_view = c.view.inverse();
    let at = |v: DVec4| (world_from_view * v).truncate().to_array();
    PeerView {
        position: at(DVec4::new(0.0, 0.0, 0.0, 1.0)),
        focal_point: at(DVec4::new(0.0, 0.0, -1.0, 1.0)),
        view_up: at(DVec4::new(0.0, 1.0, 0.0, 0.0)),
        view_angle_deg: fovy_deg,
    }
}

pub fn run(a: Args) -> Result<()> {
    anyhow::ensure!(a.frames >= 1 && a.width >= 16 && a.height >= 16, "--frames ≥ 1 and a size of at least 16x16");
    anyhow::ensure!(a.step.is_finite() && a.step > 0.0 && a.step <= 64.0, "--step {} must be in (0, 64]", a.step);
    anyhow::ensure!(a.threads >= 1 && a.threads <= 256, "--threads must be 1..=256");
    let (vol, tf) = a.scene.load()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;

    use std::borrow::Cow;
    let (scalar, bytes): (_, Cow<[u8]>) = match &vol.data {
        VoxelData::U8(v) => ("u8", Cow::Borrowed(v)),
        VoxelData::U16(v) => ("u16", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        VoxelData::F32(v) => ("f32", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
    };
    std::fs::write(a.out.join("volume.raw"), bytes).context("cannot write volume.raw")?;
    let extent = vol.extent();
    let spacing: [f64; 3] = std::array::from_fn(|k| extent[k] / vol.dims[k] as f64);
    let origin: [f64; 3] = std::array::from_fn(|k| vol.box_min()[k] + spacing[k] * 0.5);
    // VTK interpolates between points: 256 of them over the normalized range.
    let lut = tf.lut(256, 1.0);
    let (scale, offset) = vol.normalization();
    let tf_points = lut
        .rgba
        .iter()
        .enumerate()
        .map(|(i, [r, g, b, al])| {
            let x = i as f64 / 255.0;
            [(x - offset as f64) / scale as f64, *r as f64, *g as f64, *b as f64, *al as f64]
        })
        .collect();

    const FOVY: f64 = 45.0;
    let vp = Viewport::new(a.width, a.height);
    let base = Camera::orbit(vol.bounding_radius(), 0.0, 0.0, 0.0, 1.0, FOVY, vp);
    let cams: Vec<Camera> = views(a.frames).iter().map(|r| Camera { view: base.view * *r, ..base }).collect();
    let unit = vol.unit_step();
    let scene = PeerScene {
        raw: "volume.raw",
        scalar,
        dims: vol.dims,
        spacing,
        origin,
        tf: tf_points,
        opacity_unit_distance: unit,
        sample_distance: unit * a.step,
        width: a.width,
        height: a.height,
        threads: a.threads,
        views: cams.iter().map(|c| vtk_view(c, FOVY)).collect(),
    };
    std::fs::write(a.out.join("scene.json"), serde_json::to_string_pretty(&scene)?)?;

    eprintln!("VTK: {} {} {}", a.python.display(), a.vtk_script.display(), a.out.display());
    let status = std::process::Command::new(&a.python)
        .arg(&a.vtk_script)
        .arg(&a.out)
        .status()
        .with_context(|| format!("cannot run {} (--python)", a.python.display()))?;
    anyhow::ensure!(status.success(), "{} {} failed: {status}", a.python.display(), a.vtk_script.display());
    let vtk: VtkReport = serde_json::from_slice(&std::fs::read(a.out.join("vtk.json")).context("vtk.json")?)
        .context("vtk.json is not what scripts/peer_vtk.py writes")?;
    anyhow::ensure!(vtk.views.len() == cams.len(), "VTK rendered {} views of {}", vtk.views.len(), cams.len());

    let simd = SimdPath::best();
    let settings = RenderSettings {
        step_voxels: a.step as f32,
        early_termination: a.termination as f32,
        ..RenderSettings::default()
    };
    let cfg = CpuConfig {
        simd,
        threads: a.threads,
        tile: TileSize { w: 16, h: 16 },
        scheduler: Scheduler::Rayon,
        ..CpuConfig::default()
    };
    let renderer = Renderer::new(std::sync::Arc::new(vol.clone()), &tf, settings, BackendKind::Cpu(cfg))?;
    let (times, psnr) = with_threads(a.threads, || -> Result<_> {
        for c in &cams {
            std::hint::black_box(renderer.render(c)?);
        }
        let (mut times, mut psnr) = (Vec::new(), Vec::new());
        for (i, c) in cams.iter().enumerate() {
            let start = Instant::now();
            let out = renderer.render(c)?;
            times.push(start.elapsed().as_secs_f64() * 1e3);
            let f = &out.frame;
            image::save_buffer(
                a.out.join(format!("voxwarp_{i:03}.png")),
                &f.color,
                f.width,
                f.height,
                image::ColorType::Rgba8,
            )?;
            let theirs = image::open(a.out.join(format!("vtk_{i:03}.png")))
                .with_context(|| format!("vtk_{i:03}.png"))?
                .to_rgba8();
            anyhow::ensure!(
                theirs.dimensions() == (f.width, f.height),
                "VTK's image {i} is {:?}, not {}x{}",
                theirs.dimensions(),
                f.width,
                f.height
            );
            psnr.push(metrics::psnr(&f.color, theirs.as_raw()));
        }
        Ok((times, psnr))
    })??;

    let stats = |mut v: Vec<f64>| (v.iter().sum::<f64>() / v.len() as f64, median_p99(&mut v).0);
    let (vtk_mean, vtk_median) = stats(vtk.views.iter().map(|v| v.mapper_ms).collect());
    let (wall_mean, wall_median) = stats(vtk.views.iter().map(|v| v.wall_ms).collect());
    let (ours_mean, ours_median) = stats(times);
    let row = |renderer: String, threads, mean: f64, median| Row {
        renderer,
        threads,
        ms_mean: mean,
        ms_median: median,
        fps: 1e3 / mean,
        speedup_over_vtk: vtk_mean / mean,
    };
    let rows = vec![
        row("VTK vtkFixedPointVolumeRayCastMapper (mapper time)".into(), vtk.threads, vtk_mean, vtk_median),
        row("VTK, whole Render() call".into(), vtk.threads, wall_mean, wall_median),
        row(format!("voxwarp cpu {}", simd.name()), a.threads, ours_mean, ours_median),
    ];
    let finite: Vec<f64> = psnr.iter().copied().filter(|p| p.is_finite()).collect();
    let report = Report {
        machine: machine(),
        volume: vol.name.clone(),
        tf: a.scene.tf.clone(),
        width: a.width,
        height: a.height,
        views: cams.len(),
        step_voxels: a.step,
        vtk_version: vtk.vtk_version,
        vtk_window: vtk.window,
        psnr_mean_db: finite.iter().sum::<f64>() / finite.len().max(1) as f64,
        psnr_min_db: psnr.iter().copied().fold(f64::INFINITY, f64::min),
        psnr_db: psnr,
        rows,
    };
    let table: Vec<Vec<String>> = report
        .rows
        .iter()
        .map(|r| {
            vec![
                r.renderer.clone(),
                r.threads.to_string(),
                format!("{:.1}", r.ms_mean),
                format!("{:.1}", r.ms_median),
                format!("{:.1}", r.fps),
                format!("{:.2}", r.speedup_over_vtk),
            ]
        })
        .collect();
    println!(
        "## voxwarp against VTK {} ({}): {}, tf {}, {}x{}, {} views, step {} voxel\n",
        report.vtk_version, report.vtk_window, report.volume, report.tf, a.width, a.height, report.views, a.step
    );
    println!("{}", markdown_table(&["renderer", "threads", "ms mean", "ms median", "fps", "× VTK mapper"], &table));
    println!(
        "\nPSNR of voxwarp's image against VTK's: mean {:.1} dB, min {:.1} dB (images in {})",
        report.psnr_mean_db,
        report.psnr_min_db,
        a.out.display()
    );
    if let Some(p) = &a.json {
        write_json(p, &serde_json::to_value(&report)?)?;
    }
    Ok(())
}
