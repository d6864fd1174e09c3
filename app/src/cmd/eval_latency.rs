//! `voxwarp eval latency`: the ablation of the latency-hiding levers. Each configuration is one
//! headless demo run (in-process server, simulated link, the builtin walk), judged after the run
//! against ground truth rendered at each sampled vsync's displayed pose.

use super::demo::{headless_report, DemoArgs};
use super::eval::LatencyArgs;
use crate::output::{markdown_table, write_json};
use crate::viewer::core::headless::Report;
use crate::{machine, plot};
use anyhow::{Context, Result};
use clap::Parser;
use serde::Serialize;

/// One configuration: which levers are on.
#[derive(Clone, Copy)]
struct Config {
    name: &'static str,
    reproject: bool,
    predict: bool,
    guard: bool,
    fill: bool,
    deferred: bool,
}

const fn cfg(name: &'static str, predict: bool, guard: bool, fill: bool, deferred: bool) -> Config {
    Config { name, reproject: true, predict, guard, fill, deferred }
}

/// No reprojection; every lever off; each alone; all; all but each.
const CONFIGS: [Config; 11] = [
    Config { name: "no reprojection", reproject: false, predict: false, guard: false, fill: false, deferred: false },
    cfg("levers off", false, false, false, false),
    cfg("+ predict", true, false, false, false),
    cfg("+ guard band", false, true, false, false),
    cfg("+ two-frame fill", false, false, true, false),
    cfg("+ display lighting", false, false, false, true),
    cfg("all levers", true, true, true, true),
    cfg("all − predict", false, true, true, true),
    cfg("all − guard band", true, false, true, true),
    cfg("all − fill", true, true, false, true),
    cfg("all − display lighting", true, true, true, false),
];

#[derive(Parser)]
struct DemoCli {
    #[command(flatten)]
    demo: DemoArgs,
}

/// One row of `runs` (keys fixed by `../shared/interfaces.md`, more after them).
#[derive(Serialize)]
struct Run {
    predict: String,
    guard_band_deg: f64,
    fill: &'static str,
    lighting: &'static str,
    psnr_db_p50: f64,
    psnr_db_p5: f64,
    ssim_p50: f64,
    holes_p50: f64,
    holes_p95: f64,
    frame_age_ms_p50: f64,
    warp_deg_p50: f64,
    ms_per_eye: f64,
    bytes_per_frame: f64,
    name: &'static str,
    /// Holes counted (as the background they show): what reaches the eye.
    psnr_shown_db_p50: f64,
    /// Holes in the image's border ring, where the truth reaches it (NaN: it never does).
    border_holes_p50: f64,
    reprojection: bool,
    guard_band: String,
    missed_vsyncs: usize,
    displayed_frames: usize,
    psnr_no_reprojection_db_p50: f64,
    warp_of_truth_db_p50: f64,
    frame_db_p50: f64,
    prediction_error_deg_p50: f64,
    render_ms_per_eye: f64,
    final_level: &'static str,
}

#[derive(Serialize)]
struct Output {
    command: &'static str,
    volume: String,
    tf: String,
    latency_ms: f64,
    seconds: f64,
    size: String,
    depth_range: String,
    mesh_slopes: bool,
    frame_scale: f64,
    runs: Vec<Run>,
    machine: machine::Machine,
}

fn args(a: &LatencyArgs, c: &Config, out: &std::path::Path) -> Vec<String> {
    let on = |b: bool, yes: &str, no: &str| if b { yes.to_string() } else { no.to_string() };
    let mut v: Vec<String> = ["demo", "--headless"].map(String::from).to_vec();
    for (k, val) in [
        ("--seconds", a.seconds.to_string()),
        ("--latency", a.latency.to_string()),
        ("--size", a.size.clone()),
        ("--tf", a.tf.clone()),
        ("--out", out.display().to_string()),
        ("--predict", on(c.predict, "auto", "off")),
        ("--guard-band", on(c.guard, "auto", "0")),
        ("--fill", on(c.fill, "two-frame", "off")),
        ("--lighting", on(c.deferred, "display", "server")),
        ("--adapt", on(a.adapt == super::demo::OnOff::On, "on", "off")),
        ("--mesh-slopes", on(a.mesh_slopes == super::demo::OnOff::On, "on", "off")),
        ("--frame-scale", a.frame_scale.to_string()),
        ("--step", a.step.to_string()),
        ("--depth-range", a.depth_range.name().to_string()),
        ("--gradient", render_backend::raycast::Gradient::from(a.gradient).name().to_string()),
    ] {
        v.extend([k.to_string(), val]);
    }
    if let Some(vol) = &a.volume {
        v.extend(["--volume".into(), vol.clone()]);
    }
    if !c.reproject {
        v.push("--no-reprojection".into());
    }
    if a.preintegrated {
        v.push("--preintegrated".into());
    }
    v
}

fn row(c: &Config, r: &Report) -> Run {
    let d = &r.display;
    Run {
        predict: d.prediction.predict.clone(),
        guard_band_deg: d.levers.guard_band_deg.p50,
        fill: d.levers.fill,
        lighting: d.levers.lighting,
        psnr_db_p50: r.psnr_db.p50,
        psnr_db_p5: r.psnr_db.p5,
        ssim_p50: r.ssim.p50,
        holes_p50: r.holes_fraction.p50,
        holes_p95: r.holes_fraction.p95,
        frame_age_ms_p50: d.frame_age_ms.p50,
        warp_deg_p50: d.warp_deg.p50,
        // Mono: one eye per vsync.
        ms_per_eye: d.quality.work_ms.p50,
        bytes_per_frame: r.bytes_per_pair,
        name: c.name,
        psnr_shown_db_p50: r.psnr_shown_db.p50,
        border_holes_p50: r.border_holes_fraction.p50,
        reprojection: c.reproject,
        guard_band: d.levers.guard_band.clone(),
        missed_vsyncs: d.missed_vsyncs,
        displayed_frames: d.displayed_frames,
        psnr_no_reprojection_db_p50: r.psnr_no_reprojection_db.p50,
        warp_of_truth_db_p50: r.error_split.warp_of_truth_db.p50,
        frame_db_p50: r.error_split.frame_db.p50,
        prediction_error_deg_p50: d.prediction.error_deg.p50,
        render_ms_per_eye: r.render_ms_per_eye,
        final_level: d.quality.final_level,
    }
}

pub fn run(a: LatencyArgs) -> Result<()> {
    anyhow::ensure!(a.seconds > 0.0 && a.seconds <= 600.0, "--seconds must be in (0, 600]");
    // The servers render on the global pool, below the display (as `demo` does).
    crate::priority::lower_global_render_pool();
    let (mut runs, mut series) = (Vec::new(), Vec::new());
    anyhow::ensure!(
        a.only.as_ref().is_none_or(|o| CONFIGS.iter().any(|c| c.name.contains(o.as_str()))),
        "--only {:?} names no configuration",
        a.only
    );
    for c in CONFIGS.iter().filter(|c| a.only.as_ref().is_none_or(|o| c.name.contains(o.as_str()))) {
        let dir = a.out.join(c.name.replace([' ', '+', '−'], "").replace("--", "-"));
        let mut cli = DemoCli::try_parse_from(args(&a, c, &dir)).context("eval latency: the demo's flags")?;
        eprintln!("eval latency: {}", c.name);
        let r = headless_report(&mut cli.demo).with_context(|| format!("run '{}'", c.name))?;
        series.push((c.name.to_string(), r.psnr_over_time.iter().map(|p| (p[0] * 1e-3, p[1])).collect()));
        runs.push(row(c, &r));
    }
    let f = |v: f64, d: usize| if v.is_finite() { format!("{v:.d$}") } else { "–".into() };
    let rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            vec![
                r.name.to_string(),
                f(r.psnr_db_p50, 1),
                f(r.psnr_shown_db_p50, 1),
                f(r.psnr_db_p5, 1),
                f(r.ssim_p50, 3),
                format!("{} / {}", f(100.0 * r.holes_p50, 2), f(100.0 * r.holes_p95, 2)),
                f(r.frame_age_ms_p50, 0),
                f(r.warp_deg_p50, 2),
                f(r.guard_band_deg, 1),
                f(r.ms_per_eye, 2),
                f(r.render_ms_per_eye, 1),
                f(r.bytes_per_frame / 1024.0, 0),
                r.missed_vsyncs.to_string(),
                f(r.warp_of_truth_db_p50, 1),
                f(r.frame_db_p50, 1),
                r.final_level.to_string(),
            ]
        })
        .collect();
    println!(
        "{}",
        markdown_table(
            &[
                "configuration",
                "PSNR p50 dB",
                "shown PSNR p50 dB",
                "PSNR p5 dB",
                "SSIM p50",
                "holes p50 / p95 %",
                "frame age ms",
                "warp °",
                "guard band °",
                "display ms/eye",
                "render ms/eye",
                "KiB/pair",
                "missed",
                "warp of truth dB",
                "frame dB",
                "level",
            ],
            &rows
        )
    );
    plot::lines(&a.plot, "Displayed PSNR over time", "time (s)", "PSNR (dB)", &series)?;
    println!("plot: {}", a.plot.display());
    if let Some(path) = &a.json {
        let out = Output {
            command: "eval latency",
            volume: a.volume.clone().unwrap_or_else(|| "default".into()),
            tf: a.tf.clone(),
            latency_ms: a.latency,
            seconds: a.seconds,
            size: a.size.clone(),
            depth_range: a.depth_range.name().into(),
            mesh_slopes: a.mesh_slopes == super::demo::OnOff::On,
            frame_scale: a.frame_scale,
            runs,
            machine: machine::machine(),
        };
        write_json(path, &serde_json::to_value(&out)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
