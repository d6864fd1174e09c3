//! `voxwarp bench …`: timings that print figures (markdown on stdout, JSON with --json).

use super::common::{with_threads, SceneArgs};
use crate::machine;
use crate::output::{markdown_table, median_p99, write_json};
use crate::viewer::core::Fill;
use anyhow::Result;
use clap::{Subcommand, ValueEnum};
use render_backend::raycast::Reference;
use render_backend::RenderSettings;
use reprojection::gpu::{GpuContext, GpuReprojector};
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, Eye, Lighting, Viewport};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum Bench {
    /// Render timing, following the thesis protocol (5.4).
    Render(super::bench_render::Args),
    /// Compression ratio and speed for color and depth.
    Codec(super::bench_net::CodecArgs),
    /// Frames rendered per second against frames received per second under simulated links.
    Link(super::bench_net::LinkArgs),
    /// Reprojection time per eye and frame size.
    Reproject(ReprojectArgs),
    /// How fast the resource manager hands a freed seat to the next client in line.
    Manager(super::bench_net::ManagerArgs),
    /// Load time of a generated DICOM series against the same voxels as one raw file.
    Load(super::bench_load::Args),
    /// voxwarp's CPU ray caster against VTK's fixed-point CPU mapper, same scene, one run.
    Peer(super::bench_peer::Args),
    /// Sort-last render and composite time, bytes and peak memory per rank, under `mpirun -n N`
    /// (a build with --features mpi).
    Composite(super::bench_composite::Args),
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReprojectBackend {
    Cpu,
    Gpu,
}

/// What the CPU reprojector writes out.
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resolve {
    /// Color, depth and holes, as evaluations read.
    Full,
    /// Color and holes, as the display does.
    Color,
    /// Color and holes through 32-bit keys (12-bit z, 7-7-6-bit RGB; `Reprojector::packed`).
    Packed,
}

impl Resolve {
    fn name(self) -> &'static str {
        match self {
            Resolve::Full => "full",
            Resolve::Color => "color",
            Resolve::Packed => "packed",
        }
    }
}

#[derive(clap::Args)]
pub struct ReprojectArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    #[arg(long, value_enum, default_value = "cpu")]
    pub backend: ReprojectBackend,
    /// Methods, comma-separated: points, mesh.
    #[arg(long, value_delimiter = ',', default_value = "points,mesh")]
    pub methods: Vec<Method>,
    /// Frame sizes WxH, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1920x1080", value_parser = parse_size)]
    pub sizes: Vec<(u32, u32)>,
    /// Hole filling, comma-separated: off, two-frame (a second, older frame 4° away warped
    /// into the same depth test).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "off")]
    pub fill: Vec<Fill>,
    /// Lighting, comma-separated: server (lit frames), display (unlit frames with normals,
    /// lit by the reprojector).
    #[arg(long, value_delimiter = ',', default_value = "server")]
    pub lighting: Vec<Lighting>,
    /// What the CPU reprojector resolves, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "full")]
    pub resolve: Vec<Resolve>,
    /// Timed frames per method and size (each frame reprojects both eyes).
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(b: Bench) -> Result<()> {
    match b {
        Bench::Render(a) => super::bench_render::run(a),
        Bench::Codec(a) => super::bench_net::codec(a),
        Bench::Link(a) => super::bench_net::link(a),
        Bench::Manager(a) => super::bench_net::manager(a),
        Bench::Load(a) => super::bench_load::run(a),
        Bench::Peer(a) => super::bench_peer::run(a),
        Bench::Composite(a) => super::bench_composite::run(a),
        Bench::Reproject(a) => {
            let threads = a.threads;
            with_threads(threads, || reproject(a))?
        }
    }
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s.split_once('x').ok_or_else(|| anyhow::anyhow!("size '{s}' is not WxH"))?;
    let (w, h): (u32, u32) = (w.parse()?, h.parse()?);
    anyhow::ensure!((16..=8192).contains(&w) && (16..=8192).contains(&h), "size {s} out of range");
    Ok((w, h))
}

fn reproject(a: ReprojectArgs) -> Result<()> {
    anyhow::ensure!(a.frames >= 1, "--frames must be at least 1");
    let (vol, tf) = a.scene.load()?;
    let gpu = match a.backend {
        ReprojectBackend::Gpu => {
            let ctx = GpuContext::new()?;
            eprintln!("GPU: {}", ctx.describe());
            Some(ctx)
        }
        ReprojectBackend::Cpu => None,
    };
    let backend = if gpu.is_some() { "gpu" } else { "cpu" };
    // The GPU reprojector renders into a texture: there is no resolve to choose.
    let resolves = if gpu.is_some() { vec![Resolve::Full] } else { a.resolve.clone() };
    let resolve = |r: Resolve| if gpu.is_some() { "-" } else { r.name() };
    let mut rows = Vec::new();
    let mut runs = Vec::new();
    for &(w, h) in &a.sizes {
        let vp = Viewport::new(w, h);
        let cam = |yaw: f64| Camera::orbit(vol.bounding_radius(), yaw, 15.0, 0.0, 0.8, 45.0, vp);
        // One CPU reprojector per eye, as the display keeps them (two z-buffers in turn).
        let mut rps = [Reprojector::new(), Reprojector::new()];
        let mut grp = gpu.as_ref().map(GpuReprojector::new);
        let mut combos = Vec::new();
        for &m in &a.methods {
            for &f in &a.fill {
                for &l in &a.lighting {
                    combos.extend(resolves.iter().map(|&r| (m, f, l, r)));
                }
            }
        }
        for (m, fill, lighting, res) in combos {
            for rp in &mut rps {
                rp.color_only = res != Resolve::Full;
                rp.packed = res == Resolve::Packed;
            }
            let settings = RenderSettings { shading: Some(Default::default()), lighting, ..RenderSettings::default() };
            let lut = settings.lut(&tf);
            let render = |yaw: f64| Reference::new(&vol, &lut, &settings).render(&cam(yaw)).frame;
            let mut frame = render(30.0);
            frame.eye = Eye::Left;
            let older = (fill == Fill::TwoFrame).then(|| render(26.0));
            let frames: Vec<&reprojection::Frame25D> = std::iter::once(&frame).chain(older.as_ref()).collect();
            {
                let (mut per_eye, mut gpu_pass, mut uploads) = (Vec::new(), Vec::new(), Vec::new());
                // Warm-up.
                match &mut grp {
                    Some(g) => {
                        for (slot, f) in frames.iter().enumerate() {
                            g.upload_slot(slot, f);
                        }
                        g.set_active(frames.len());
                        g.reproject_timed(&cam(31.0), m)?;
                    }
                    None => {
                        for rp in &mut rps {
                            rp.reproject_all(&frames, &cam(31.0), m);
                        }
                    }
                }
                for k in 0..a.frames {
                    if let (Some(g), Some(ctx)) = (&mut grp, &gpu) {
                        // A new frame arrives: only the two textures change.
                        let t = Instant::now();
                        g.upload_slot(0, &frame);
                        ctx.wait()?;
                        uploads.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    // Two eyes 6.4 cm apart (of a ~2 m head-sized volume), drifting like a head.
                    let yaw = 30.0 + (k as f64 * 0.1).sin() * 3.0;
                    for (eye, eye_yaw) in [yaw - 0.9, yaw + 0.9].into_iter().enumerate() {
                        match &mut grp {
                            Some(g) => {
                                let t = g.reproject_timed(&cam(eye_yaw), m)?;
                                per_eye.push(t.wall_ms);
                                gpu_pass.extend(t.gpu_ms);
                            }
                            None => {
                                let t = Instant::now();
                                let img = rps[eye].reproject_all(&frames, &cam(eye_yaw), m);
                                std::hint::black_box(img.color.first());
                                per_eye.push(t.elapsed().as_secs_f64() * 1e3);
                            }
                        }
                    }
                }
                let (med, p99) = median_p99(&mut per_eye);
                let gpu_med = (!gpu_pass.is_empty()).then(|| median_p99(&mut gpu_pass));
                let upload = (!uploads.is_empty()).then(|| median_p99(&mut uploads).0);
                let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
                rows.push(vec![
                    backend.into(),
                    m.to_string(),
                    fill.name().into(),
                    lighting.name().into(),
                    resolve(res).into(),
                    format!("{w}x{h}"),
                    format!("{med:.2}"),
                    format!("{p99:.2}"),
                    opt(gpu_med.map(|g| g.0)),
                    opt(upload),
                    format!("{:.1}", 1e3 / (2.0 * med)),
                ]);
                runs.push(json!({
                    "backend": backend, "method": m.name(), "fill": fill.name(), "lighting": lighting.name(),
                    "resolve": resolve(res),
                    "width": w, "height": h,
                    "ms_per_eye_median": med, "ms_per_eye_p99": p99, "eyes": per_eye.len(),
                    "gpu_pass_ms_median": gpu_med.map(|g| g.0), "gpu_pass_ms_p99": gpu_med.map(|g| g.1),
                    "upload_ms_median": upload,
                }));
            }
        }
    }
    let adapter = gpu.as_ref().map(|g| g.describe());
    match &adapter {
        Some(d) => println!("## Reprojection timing ({}, {d})\n", vol.name),
        None => println!("## Reprojection timing ({}, {} threads)\n", vol.name, rayon::current_num_threads()),
    }
    println!(
        "{}",
        markdown_table(
            &[
                "backend",
                "method",
                "fill",
                "lighting",
                "resolve",
                "size",
                "ms/eye median",
                "ms/eye p99",
                "GPU pass ms median",
                "upload ms",
                "stereo fps"
            ],
            &rows
        )
    );
    if gpu.is_some() {
        println!("ms/eye is encode + submit + wait on the CPU clock; the GPU pass is timed with timestamp queries.");
    }
    if let Some(p) = &a.json {
        write_json(
            p,
            &json!({"runs": runs, "volume": vol.name, "threads": rayon::current_num_threads(), "adapter": adapter,
                    "machine": machine::machine(), "version": machine::VERSION}),
        )?;
    }
    Ok(())
}
