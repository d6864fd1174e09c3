//! `voxwarp eval render`: speed against error of the ray caster itself. Each step, with and
//! without pre-integration, against a supersampled render (step 1/16, plain sampling) of the same
//! view, and its view stability: how much the render changes, beyond geometry, when the view
//! turns by half a degree.

use super::common::{with_threads, SceneArgs};
use crate::output::{markdown_table, median_p99, split_list, write_serialized};
use crate::{machine, plot};
use anyhow::{Context, Result};
use render_backend::cpu::CpuConfig;
use render_backend::raycast::Gradient;
use render_backend::{BackendKind, RenderSettings, Renderer, Shading, TransferFunction, Volume};
use reprojection::metrics::{psnr_masked, rectified_psnr, ssim};
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, Frame25D, Viewport};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// The supersampled reference's step, in voxels.
pub const REFERENCE_STEP: f32 = 1.0 / 16.0;
/// The turn between the two renders of the stability measure.
const STABILITY_DEG: f64 = 0.5;

#[derive(clap::Args)]
pub struct RenderEvalArgs {
    /// Volumes, comma-separated (see `render --help`).
    #[arg(long, default_value = "builtin:marschner-lobb")]
    pub volume: String,
    /// Transfer functions, comma-separated.
    #[arg(long, default_value = "iso,ramp")]
    pub tf: String,
    /// Steps in voxels, comma-separated (each in [1/16, 16]).
    #[arg(long, value_delimiter = ',', default_value = "2,1,0.5,0.25", value_parser = step)]
    pub steps: Vec<f32>,
    /// Which sampling: off, on, or both (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "off,on")]
    pub preintegrated: Vec<super::demo::OnOff>,
    /// Blinn–Phong shading, as the demo renders (a shaded isosurface shows the most grain).
    #[arg(long, value_enum, default_value = "on")]
    pub shading: super::demo::OnOff,
    /// Which gradients shading estimates normals with, comma-separated: central, smooth, or
    /// both (each judged against its own supersampled render; see `render --gradient`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "central")]
    pub gradient: Vec<super::common::GradientArg>,
    #[arg(long, default_value_t = 480)]
    pub width: u32,
    #[arg(long, default_value_t = 270)]
    pub height: u32,
    /// The start view (eval reproject turns from it).
    #[command(flatten)]
    pub view: super::common::OrbitArgs,
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// PSNR against ms per frame, one line per volume, TF and sampling.
    #[arg(long, default_value = "out/eval-render.png")]
    pub plot: PathBuf,
}

/// One row of `runs` (keys from interfaces.md).
#[derive(Clone, Debug, Serialize)]
pub struct RenderRun {
    pub volume: String,
    pub tf: String,
    pub step: f32,
    pub preintegrated: bool,
    /// The shading's gradient estimator (`render --gradient`).
    pub gradient: &'static str,
    /// Against the supersampled reference.
    pub psnr_db: f64,
    pub ssim: f64,
    /// Median of three renders on the cpu backend.
    pub ms: f64,
    pub samples: u64,
    /// PSNR of the render turned by ½° against the render warped there (holes left out).
    pub stability_db: f64,
}

#[derive(Serialize)]
struct Report {
    width: u32,
    height: u32,
    reference_step: f32,
    shading: bool,
    /// The supersampled reference's own stability: what the warp alone costs.
    reference_stability: Vec<ReferenceStability>,
    runs: Vec<RenderRun>,
    machine: machine::Machine,
    version: &'static str,
}

#[derive(Serialize)]
struct ReferenceStability {
    volume: String,
    tf: String,
    gradient: &'static str,
    stability_db: f64,
}

pub fn run(a: RenderEvalArgs) -> Result<()> {
    let threads = a.view.threads;
    with_threads(threads, || evaluate(a))?
}

/// One `--steps` value: voxels in [1/16, 16].
fn step(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && (REFERENCE_STEP..=16.0).contains(&v) => Ok(v),
        _ => Err(format!("'{s}' is not a step in voxels from 1/16 to 16")),
    }
}

struct Views {
    at: Camera,
    turned: Camera,
}

fn render(vol: &Arc<Volume>, tf: &TransferFunction, settings: RenderSettings, views: &Views) -> Result<Rendered> {
    let r = Renderer::new(vol.clone(), tf, settings, BackendKind::Cpu(CpuConfig::default()))?;
    let mut times = Vec::with_capacity(3);
    let mut out = None;
    for _ in 0..3 {
        let t = Instant::now();
        let o = r.render(&views.at)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        out = Some(o);
    }
    let out = out.expect("three renders");
    let turned = r.render(&views.turned)?.frame;
    Ok(Rendered { ms: median_p99(&mut times).0, samples: out.stats.samples, at: out.frame, turned })
}

struct Rendered {
    at: Frame25D,
    turned: Frame25D,
    ms: f64,
    samples: u64,
}

/// PSNR of `turned` against `at` warped to its pose (mesh), over the pixels the warp covers.
fn stability(rp: &mut Reprojector, r: &Rendered) -> f64 {
    let img = rp.reproject(&r.at, &r.turned.camera(), Method::Mesh);
    rectified_psnr(&img.color, &img.hole, &r.turned.color)
}

fn evaluate(a: RenderEvalArgs) -> Result<()> {
    anyhow::ensure!(
        (8..=4096).contains(&a.width) && (8..=4096).contains(&a.height),
        "--width/--height must be 8..=4096"
    );
    let steps = &a.steps;
    let pre: Vec<bool> = a.preintegrated.iter().map(|&p| p == super::demo::OnOff::On).collect();
    let gradients: Vec<Gradient> = a.gradient.iter().map(|&g| g.into()).collect();
    let vp = Viewport::new(a.width, a.height);
    let shading = (a.shading == super::demo::OnOff::On).then(Shading::default);
    let mut runs = Vec::new();
    let mut reference_stability = Vec::new();
    let mut rp = Reprojector::new();
    for volume in split_list(&a.volume) {
        for tf_spec in split_list(&a.tf) {
            let scene = SceneArgs { volume: volume.clone(), tf: tf_spec.clone(), max_volume_mb: a.view.max_volume_mb };
            let (vol, tf) = scene.load().with_context(|| format!("setup {volume} / {tf_spec}"))?;
            let vol = Arc::new(vol);
            let cam =
                |yaw: f64| Camera::orbit(vol.bounding_radius(), yaw, a.view.pitch, 0.0, a.view.distance, 45.0, vp);
            let views = Views { at: cam(a.view.yaw), turned: cam(a.view.yaw + STABILITY_DEG) };
            for &gradient in &gradients {
                let settings = |step: f32, preintegrated: bool| RenderSettings {
                    step_voxels: step,
                    preintegrated,
                    shading,
                    gradient,
                    ..RenderSettings::default()
                };
                let truth = render(&vol, &tf, settings(REFERENCE_STEP, false), &views)?;
                reference_stability.push(ReferenceStability {
                    volume: vol.name.clone(),
                    tf: tf.name.clone(),
                    gradient: gradient.name(),
                    stability_db: stability(&mut rp, &truth),
                });
                for &p in &pre {
                    for &step in steps {
                        let r = render(&vol, &tf, settings(step, p), &views)?;
                        runs.push(RenderRun {
                            volume: vol.name.clone(),
                            tf: tf.name.clone(),
                            step,
                            preintegrated: p,
                            gradient: gradient.name(),
                            psnr_db: psnr_masked(&r.at.color, &truth.at.color, |_| true),
                            ssim: ssim(&r.at.color, &truth.at.color, a.width as usize, a.height as usize),
                            ms: r.ms,
                            samples: r.samples,
                            stability_db: stability(&mut rp, &r),
                        });
                    }
                }
            }
            tracing::info!("evaluated {} / {}", vol.name, tf.name);
        }
    }
    print_tables(&a, &runs, &reference_stability);
    plot_runs(&a.plot, &runs)?;
    if let Some(p) = &a.json {
        let report = Report {
            width: a.width,
            height: a.height,
            reference_step: REFERENCE_STEP,
            shading: shading.is_some(),
            reference_stability,
            runs,
            machine: machine::machine(),
            version: machine::VERSION,
        };
        write_serialized(p, &report)?;
    }
    Ok(())
}

fn print_tables(a: &RenderEvalArgs, runs: &[RenderRun], reference: &[ReferenceStability]) {
    let rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            vec![
                r.volume.clone(),
                r.tf.clone(),
                format!("{}", r.step),
                if r.preintegrated { "pre-integrated" } else { "sampled" }.into(),
                r.gradient.into(),
                format!("{:.2}", r.psnr_db),
                format!("{:.4}", r.ssim),
                format!("{:.1}", r.ms),
                format!("{:.1}", r.samples as f64 / 1e6),
                format!("{:.2}", r.stability_db),
            ]
        })
        .collect();
    println!(
        "## Rendering: speed against error ({}x{}, against step 1/16, shading {})\n",
        a.width,
        a.height,
        if a.shading == super::demo::OnOff::On { "on" } else { "off" }
    );
    let header = ["volume", "tf", "step", "sampling", "gradient", "PSNR dB", "SSIM", "ms", "Msamples", "stability dB"];
    println!("{}", markdown_table(&header, &rows));
    let rows: Vec<Vec<String>> = reference
        .iter()
        .map(|r| vec![r.volume.clone(), r.tf.clone(), r.gradient.into(), format!("{:.2}", r.stability_db)])
        .collect();
    println!("Stability of the step-1/16 reference itself (what the ½° warp alone costs):\n");
    println!("{}", markdown_table(&["volume", "tf", "gradient", "stability dB"], &rows));
}

fn plot_runs(path: &std::path::Path, runs: &[RenderRun]) -> Result<()> {
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for r in runs {
        let label = format!(
            "{} {} {} {}",
            r.volume,
            r.tf,
            if r.preintegrated { "pre-integrated" } else { "sampled" },
            r.gradient
        );
        let point = (r.ms, r.psnr_db.min(99.0));
        match series.iter_mut().find(|(l, _)| *l == label) {
            Some((_, pts)) => pts.push(point),
            None => series.push((label, vec![point])),
        }
    }
    for (_, pts) in &mut series {
        pts.sort_by(|x, y| x.0.total_cmp(&y.0));
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).ok();
    }
    plot::lines(path, "Render PSNR against time per frame", "ms per frame", "PSNR against step 1/16 (dB)", &series)?;
    println!("plot: {}", path.display());
    Ok(())
}
