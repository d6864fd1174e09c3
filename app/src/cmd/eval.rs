//! `voxwarp eval reproject`: speed against error of reprojection (thesis 6.5.2).
//!
//! For each volume and transfer function: render a start view per depth heuristic, reproject it
//! to views rotated about the volume's y axis, and compare with a fresh rendering of each.

use super::common::{with_threads, DepthBitsArg, SceneArgs};
use crate::output::{markdown_table, median_p99, split_list, write_json};
use crate::{machine, plot};
use anyhow::{Context, Result};
use clap::Subcommand;
use render_backend::{BackendKind, LayerCount, RenderSettings, Renderer};
use reprojection::metrics::{hole_fraction, rectified_psnr, ssim};
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, DepthHeuristic, DepthPrecision, Frame25D, Viewport};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum Eval {
    /// Speed against error of reprojection, per depth heuristic, method and angle.
    Reproject(ReprojectArgs),
    /// What each latency-hiding lever buys: the demo's walk, headless, with each lever on and
    /// off (an ablation), judged against the ground truth at the displayed pose.
    Latency(LatencyArgs),
    /// Speed against error of the ray caster: steps, with and without pre-integration, against a
    /// supersampled render, with the view stability of each.
    Render(super::eval_render::RenderEvalArgs),
}

#[derive(clap::Args)]
pub struct LatencyArgs {
    /// Volume (default brainsmall when installed, else builtin:marschner-lobb).
    #[arg(long)]
    pub volume: Option<String>,
    #[arg(long, default_value = "iso:0.25")]
    pub tf: String,
    /// Simulated round trip, ms.
    #[arg(long, default_value_t = 100.0)]
    pub latency: f64,
    /// Seconds per run.
    #[arg(long, default_value_t = 6.0)]
    pub seconds: f64,
    /// Ray-casting step in voxels (see `demo --step`).
    #[arg(long, default_value_t = 1.0)]
    pub step: f32,
    /// Pre-integrated transfer function on the servers and the ground truth (see `demo`).
    #[arg(long)]
    pub preintegrated: bool,
    /// How the servers and the ground truth estimate normals, in every run (see `demo --gradient`).
    #[arg(long, value_enum, default_value = "central")]
    pub gradient: super::common::GradientArg,
    /// Only the configurations whose names contain this (e.g. "all levers").
    #[arg(long)]
    pub only: Option<String>,
    #[arg(long, default_value = "640x360")]
    pub size: String,
    /// The depth range the servers' codes are spread over, in every run (see `demo`).
    #[arg(long, value_enum, default_value = super::common::DEFAULT_DEPTH_RANGE)]
    pub depth_range: super::common::DepthRangeArg,
    /// The quality governor: off (the default) judges every lever at the full mesh level, with
    /// its cost in ms/eye and missed vsyncs; on lets each run step down as the demo does.
    #[arg(long, value_enum, default_value = "off")]
    pub adapt: super::demo::OnOff,
    /// The mesh's slope test in every run (see `demo --mesh-slopes`): its on/off ablation.
    #[arg(long, value_enum, default_value = "on")]
    pub mesh_slopes: super::demo::OnOff,
    /// Frames denser than the display in every run (see `demo --frame-scale`).
    #[arg(long, default_value_t = 1.0, value_parser = super::demo::frame_scale)]
    pub frame_scale: f64,
    /// Where each run's report.json and PNGs go (one folder per run).
    #[arg(long, default_value = "out/eval-latency")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// PSNR over time, one line per configuration.
    #[arg(long, default_value = "out/eval-latency.png")]
    pub plot: PathBuf,
}

#[derive(clap::Args)]
pub struct ReprojectArgs {
    /// Volumes, comma-separated (see `render --help`).
    #[arg(long, default_value = "builtin:marschner-lobb")]
    pub volume: String,
    /// Transfer functions, comma-separated: the thesis's two setups by default.
    #[arg(long, default_value = "iso,translucent")]
    pub tf: String,
    /// Rotations about the volume's y axis, in degrees, comma-separated (each in [-180, 180]).
    #[arg(long, value_delimiter = ',', default_value = "1,2,5,10,20", value_parser = angle)]
    pub angles: Vec<f64>,
    /// Depth heuristics, comma-separated, or all.
    #[arg(long, value_delimiter = ',', default_value = "all")]
    pub heuristics: Vec<super::common::OrAll<DepthHeuristic>>,
    /// Reprojection methods, comma-separated: points (the thesis), mesh.
    #[arg(long, value_delimiter = ',', default_value = "points,mesh")]
    pub methods: Vec<Method>,
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 360)]
    pub height: u32,
    /// Ray-casting step in voxels, for the source frames and the ground truth alike.
    #[arg(long, default_value_t = 1.0)]
    pub step: f32,
    /// Source frames this many times denser per side than the target (1 to 2, as `demo
    /// --frame-scale`): the warp resamples a finer grid, so a silhouette is placed to a finer
    /// fraction of a target pixel.
    #[arg(long, default_value_t = 1.0, value_parser = super::demo::frame_scale)]
    pub frame_scale: f64,
    /// Pre-integrated transfer functions, for the source frames and the ground truth alike:
    /// off, on, or both (off,on); a bare --preintegrated is on.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "off", num_args = 0..=1, default_missing_value = "on")]
    pub preintegrated: Vec<super::demo::OnOff>,
    /// Bits per depth sample of the source frames, comma-separated: 8, 16, auto (see `render
    /// --depth-bits`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "8")]
    pub depth_bits: Vec<super::common::DepthBitsArg>,
    /// The depth range codes are spread over: box, or content.
    #[arg(long, value_enum, default_value = super::common::DEFAULT_DEPTH_RANGE)]
    pub depth_range: super::common::DepthRangeArg,
    /// Layers per source frame, comma-separated: 1 to 8, auto (see `render --layers`).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub layers: Vec<LayerCount>,
    /// The start view (eval reproject turns from it).
    #[command(flatten)]
    pub view: super::common::OrbitArgs,
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// PSNR-against-angle plot.
    #[arg(long, default_value = "out/eval-reproject.png")]
    pub plot: PathBuf,
}

pub fn run(e: Eval) -> Result<()> {
    match e {
        Eval::Reproject(a) => {
            let threads = a.view.threads;
            with_threads(threads, || reproject(a))?
        }
        Eval::Latency(a) => super::eval_latency::run(a),
        Eval::Render(a) => super::eval_render::run(a),
    }
}

struct Run {
    volume: String,
    tf: String,
    heuristic: DepthHeuristic,
    method: Method,
    /// Layers asked for (`1`, `k` or `auto`) and the source frame's count.
    layers: LayerCount,
    frame_layers: usize,
    depth_bits: u8,
    /// What the source frame asked for: 8, 16 or auto.
    depth_bits_asked: &'static str,
    preintegrated: bool,
    /// The source frame on the wire (snap color, the depth codec, crop), bytes.
    bytes: usize,
    angle: f64,
    psnr: f64,
    ssim: f64,
    holes: f64,
    ms: f64,
}

fn reproject(a: ReprojectArgs) -> Result<()> {
    anyhow::ensure!(
        a.width >= 8 && a.height >= 8 && a.width <= 8192 && a.height <= 8192,
        "--width/--height must be 8..=8192"
    );
    anyhow::ensure!(a.step > 0.0 && a.step <= 16.0, "--step {} must be in (0, 16]", a.step);
    let angles = &a.angles;
    let heuristics = super::common::OrAll::expand(&a.heuristics, || DepthHeuristic::ALL.to_vec());
    let methods = &a.methods;
    let vp = Viewport::new(a.width, a.height);
    let mut runs = Vec::new();
    let preint: Vec<bool> = a.preintegrated.iter().map(|&p| p == super::demo::OnOff::On).collect();
    let mut rp = Reprojector::new();
    for volume in split_list(&a.volume) {
        for tf_spec in split_list(&a.tf) {
            let scene = SceneArgs { volume: volume.clone(), tf: tf_spec.clone(), max_volume_mb: a.view.max_volume_mb };
            let (vol, tf) = scene.load().with_context(|| format!("setup {volume} / {tf_spec}"))?;
            let radius = vol.bounding_radius();
            let orbit = |yaw: f64, vp| Camera::orbit(radius, yaw, a.view.pitch, 0.0, a.view.distance, 45.0, vp);
            let (cam, src_cam) = (|yaw| orbit(yaw, vp), |yaw| orbit(yaw, vp.denser(a.frame_scale)));
            let vol = std::sync::Arc::new(vol);
            for &pre in &preint {
                let base = RenderSettings {
                    step_voxels: a.step,
                    preintegrated: pre,
                    depth_range: match a.depth_range {
                        super::common::DepthRangeArg::Box => render_backend::DepthRangeMode::Box,
                        super::common::DepthRangeArg::Content => render_backend::DepthRangeMode::Content,
                    },
                    ..RenderSettings::default()
                };
                let reference = Renderer::new(vol.clone(), &tf, base.clone(), BackendKind::Reference)?;
                let render =
                    |h: DepthHeuristic, layers: LayerCount, bits: DepthBitsArg, cam: &Camera| -> Result<Frame25D> {
                        let settings = RenderSettings {
                            heuristic: h,
                            layers,
                            depth_precision: if bits == DepthBitsArg::B16 {
                                DepthPrecision::Bits16
                            } else {
                                DepthPrecision::Bits8
                            },
                            depth_bits_auto: bits == DepthBitsArg::Auto,
                            ..base.clone()
                        };
                        Ok(reference.render_with(cam, &settings)?.frame)
                    };
                // Ground-truth color and coverage depend on none of the frame's choices.
                let truths: Vec<Frame25D> = angles
                    .iter()
                    .map(|&ang| {
                        render(DepthHeuristic::Entry, LayerCount::One, DepthBitsArg::B16, &cam(a.view.yaw + ang))
                    })
                    .collect::<Result<_>>()?;
                for &h in &heuristics {
                    for &b in &a.depth_bits {
                        for &layers in &a.layers {
                            let src = render(h, layers, b, &src_cam(a.view.yaw))?;
                            let bytes = wire_bytes(&src);
                            for &method in methods {
                                for (ang, truth) in angles.iter().zip(&truths) {
                                    let target = truth.camera();
                                    let mut times = Vec::with_capacity(3);
                                    for _ in 0..3 {
                                        let t = Instant::now();
                                        rp.reproject(&src, &target, method);
                                        times.push(t.elapsed().as_secs_f64() * 1e3);
                                    }
                                    let img = rp.reproject(&src, &target, method);
                                    runs.push(Run {
                                        volume: vol.name.clone(),
                                        tf: tf.name.clone(),
                                        heuristic: h,
                                        method,
                                        layers,
                                        frame_layers: src.layers.len().max(1),
                                        depth_bits: src.depth.precision().bits(),
                                        depth_bits_asked: b.name(),
                                        preintegrated: pre,
                                        bytes,
                                        angle: *ang,
                                        psnr: rectified_psnr(&img.color, &img.hole, &truth.color),
                                        ssim: ssim(&img.color, &truth.color, a.width as usize, a.height as usize),
                                        holes: hole_fraction(&img.hole, |i| !truth.depth.is_hole(i)),
                                        ms: median_p99(&mut times).0,
                                    });
                                }
                            }
                        }
                    }
                }
            }
            tracing::info!("evaluated {} / {}", vol.name, tf.name);
        }
    }
    report(&a, angles, methods, &runs)
}

fn preint_list(a: &ReprojectArgs) -> Vec<bool> {
    a.preintegrated.iter().map(|&p| p == super::demo::OnOff::On).collect()
}

/// One `--angles` value: degrees in [-180, 180].
fn angle(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v.abs() <= 180.0 => Ok(v),
        _ => Err(format!("'{s}' is not an angle in degrees from -180 to 180")),
    }
}

/// What `f` costs on the wire with the default codecs (snap color, the depth codec, crop).
fn wire_bytes(f: &Frame25D) -> usize {
    use net::wire::{ColorCodec, DepthCodec, EyeView, RenderRequest};
    let req = RenderRequest {
        timestamp_ns: 0,
        request: 0,
        eyes: vec![EyeView { eye: f.eye, view: f.view, proj: f.proj, viewport: f.viewport }],
        heuristic: DepthHeuristic::RelativeThreshold,
        lighting: Default::default(),
        acked: Vec::new(),
        step: None,
    };
    let m = net::server::encode_frame_pair(&req, 0, &[(f.clone(), 0.0)], ColorCodec::Snappy, DepthCodec::PredictSnappy);
    m.to_bytes().len()
}

fn report(a: &ReprojectArgs, angles: &[f64], methods: &[Method], runs: &[Run]) -> Result<()> {
    let rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            vec![
                r.volume.clone(),
                r.tf.clone(),
                r.heuristic.to_string(),
                r.method.to_string(),
                format!("{} ({})", r.layers, r.frame_layers),
                format!("{} ({})", r.depth_bits_asked, r.depth_bits),
                if r.preintegrated { "on" } else { "off" }.into(),
                format!("{}", r.angle),
                format!("{:.2}", r.psnr),
                format!("{:.3}", r.ssim),
                format!("{:.1}", r.holes * 100.0),
                format!("{:.2}", r.ms),
                format!("{:.0}", r.bytes as f64 / 1024.0),
            ]
        })
        .collect();
    println!("## Reprojection: speed against error ({}x{})\n", a.width, a.height);
    println!(
        "{}",
        markdown_table(
            &[
                "volume",
                "tf",
                "heuristic",
                "method",
                "layers (sent)",
                "depth bits (sent)",
                "pre-integrated",
                "angle °",
                "PSNR dB",
                "SSIM",
                "holes %",
                "ms",
                "KiB"
            ],
            &rows
        )
    );

    // Best configuration against the thesis method (points + relative-threshold), per setup and angle.
    let mut summary = Vec::new();
    let mut summary_json = Vec::new();
    let setups: Vec<(String, String)> = {
        let mut s: Vec<(String, String)> = runs.iter().map(|r| (r.volume.clone(), r.tf.clone())).collect();
        s.dedup();
        s
    };
    for (vol, tf) in &setups {
        for &ang in angles {
            let here: Vec<&Run> = runs.iter().filter(|r| &r.volume == vol && &r.tf == tf && r.angle == ang).collect();
            let thesis = here.iter().find(|r| {
                r.method == Method::Points
                    && r.heuristic == DepthHeuristic::RelativeThreshold
                    && r.layers == LayerCount::One
            });
            let Some(best) = here.iter().max_by(|x, y| x.psnr.total_cmp(&y.psnr)) else { continue };
            let (tp, th) = thesis.map_or((f64::NAN, f64::NAN), |t| (t.psnr, t.holes));
            // Without the thesis method among the runs, its cells say so ("–"), not NaN.
            let or_dash = |cell: String| if thesis.is_some() { cell } else { "–".into() };
            summary.push(vec![
                vol.clone(),
                tf.clone(),
                format!("{ang}"),
                or_dash(format!("{tp:.2} / {:.1}%", th * 100.0)),
                format!("{} + {} + {} layers", best.method, best.heuristic, best.layers),
                format!("{:.2} / {:.1}%", best.psnr, best.holes * 100.0),
                or_dash(format!("{:+.2}", best.psnr - tp)),
                or_dash(format!("{:.2}", best.holes / th)),
            ]);
            summary_json.push(json!({
                "volume": vol, "tf": tf, "angle_deg": ang,
                "thesis_psnr_db": tp, "thesis_holes_fraction": th,
                "best_method": best.method.name(), "best_heuristic": best.heuristic.name(),
                "best_layers": best.layers.to_string(), "best_frame_layers": best.frame_layers,
                "best_psnr_db": best.psnr, "best_holes_fraction": best.holes,
            }));
        }
    }
    println!("## Best against the thesis method (points + relative-threshold)\n");
    println!(
        "{}",
        markdown_table(
            &["volume", "tf", "angle °", "thesis PSNR / holes", "best", "best PSNR / holes", "Δ dB", "holes ratio"],
            &summary
        )
    );

    // Plot: per method, mean PSNR over setups for its best heuristic at each angle.
    let series: Vec<(String, Vec<(f64, f64)>)> = methods
        .iter()
        .flat_map(|&m| {
            [("relative-threshold", Some(DepthHeuristic::RelativeThreshold)), ("best heuristic", None)].map(
                |(label, h)| {
                    let pts = angles
                        .iter()
                        .map(|&ang| {
                            let vals: Vec<f64> = setups
                                .iter()
                                .map(|(v, t)| {
                                    runs.iter()
                                        .filter(|r| &r.volume == v && &r.tf == t && r.angle == ang && r.method == m)
                                        .filter(|r| h.is_none_or(|h| r.heuristic == h))
                                        .map(|r| r.psnr)
                                        .fold(f64::NEG_INFINITY, f64::max)
                                })
                                .collect();
                            (ang, vals.iter().sum::<f64>() / vals.len().max(1) as f64)
                        })
                        .collect();
                    (format!("{m} ({label})"), pts)
                },
            )
        })
        .collect();
    if let Some(dir) = a.plot.parent() {
        std::fs::create_dir_all(dir).ok();
    }
    plot::lines(&a.plot, "Rectified PSNR against warp angle", "rotation about y (degrees)", "PSNR (dB)", &series)?;
    println!("plot: {}", a.plot.display());

    if let Some(p) = &a.json {
        let runs_json: Vec<_> = runs
            .iter()
            .map(|r| {
                json!({
                    "volume": r.volume, "tf": r.tf, "heuristic": r.heuristic.name(), "method": r.method.name(),
                    "layers": r.layers.to_string(), "frame_layers": r.frame_layers, "bytes": r.bytes,
                    "depth_bits": r.depth_bits, "depth_bits_asked": r.depth_bits_asked, "preintegrated": r.preintegrated,
                    "angle_deg": r.angle, "psnr_db": r.psnr, "ssim": r.ssim, "holes_fraction": r.holes, "ms": r.ms,
                })
            })
            .collect();
        write_json(
            p,
            &json!({
                "width": a.width, "height": a.height, "step": a.step, "frame_scale": a.frame_scale, "preintegrated": preint_list(a),
                "runs": runs_json, "summary": summary_json,
                "machine": machine::machine(), "version": machine::VERSION,
            }),
        )?;
    }
    Ok(())
}
