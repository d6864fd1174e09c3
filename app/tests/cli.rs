//! The real `voxwarp` binary, run as a user would.

use std::path::PathBuf;
use std::process::{Command, Output};

/// Runs voxwarp; whatever it printed, its markdown tables must be rectangular.
fn voxwarp(args: &[&str]) -> Output {
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp")).args(args).output().expect("voxwarp runs");
    tables_are_rectangular(&String::from_utf8_lossy(&o.stdout));
    o
}

/// Runs a command that writes `--json PATH` (appended here), asserts it succeeded, and returns
/// the JSON.
fn voxwarp_json(args: &[&str], json: &std::path::Path) -> serde_json::Value {
    let mut all = args.to_vec();
    all.extend(["--json", json.to_str().unwrap()]);
    let o = voxwarp(&all);
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn brainsmall_installed() -> bool {
    let p = std::path::Path::new("/usr/share/doc/libvolpack1-dev/examples/brainsmall.den");
    if !p.exists() {
        assert!(std::env::var("CI").map_or(true, |v| v != "true"), "CI=true but brainsmall is not installed");
        eprintln!("SKIP brainsmall: {} missing", p.display());
    }
    p.exists()
}

#[test]
fn render_writes_pngs_and_stats_for_every_volume_and_heuristic() {
    let dir = scratch("render");
    let mut volumes = vec!["builtin:marschner-lobb", "builtin:nested-spheres", "builtin:gradient", "builtin:sphere"];
    if brainsmall_installed() {
        volumes.push("brainsmall");
    }
    let heuristics =
        ["entry", "exit", "midpoint", "peak", "threshold", "gradient", "relative-threshold", "entry-exit-mean"];
    for vol in &volumes {
        for h in heuristics {
            let color = dir.join("c.png");
            let depth = dir.join("d.png");
            let json = dir.join("s.json");
            let out = voxwarp(&[
                "render",
                "--volume",
                vol,
                "--width",
                "48",
                "--height",
                "32",
                "--heuristic",
                h,
                "--out",
                color.to_str().unwrap(),
                "--depth-out",
                depth.to_str().unwrap(),
                "--json",
                json.to_str().unwrap(),
            ]);
            assert!(out.status.success(), "{vol} {h}: {}", String::from_utf8_lossy(&out.stderr));
            let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
            for key in [
                "width",
                "height",
                "backend",
                "simd",
                "ms",
                "covered_fraction",
                "depth_range",
                "heuristic",
                "holes_fraction",
                "machine",
                "version",
            ] {
                assert!(stats.get(key).is_some(), "{vol} {h}: key {key} missing");
            }
            assert_eq!(stats["heuristic"], h);
            assert!(stats["covered_fraction"].as_f64().unwrap() > 0.05, "{vol}: volume not in view");
            let r = stats["depth_range"].as_array().unwrap();
            let (n, f) = (r[0].as_f64().unwrap(), r[1].as_f64().unwrap());
            assert!((0.0..=1.0).contains(&n) && n < f && f <= 1.0, "{vol}: depth range {n}..{f}");
            let img = image::open(&color).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (48, 32));
            assert!(img.pixels().any(|p| p.0.iter().any(|&c| c > 20)), "{vol} {h}: blank image");
            let d = image::open(&depth).unwrap().to_luma8();
            assert!(d.pixels().any(|p| p.0[0] > 0), "{vol} {h}: no depth");
        }
    }
}

#[test]
fn bad_flags_and_files_get_clear_errors() {
    let dir = scratch("bad");
    let out_png = dir.join("x.png");
    let out = out_png.to_str().unwrap();
    let peer = dir.join("peer");
    let peer = peer.to_str().unwrap();
    let cases: [(&[&str], &str); 18] = [
        (&["render", "--heuristic", "deepest", "--out", out], "unknown depth heuristic 'deepest'"),
        (&["render", "--shading", "--gradient", "sobel", "--out", out], "invalid value 'sobel' for '--gradient"),
        (&["eval", "render", "--gradient", "central,sobel", "--plot", out], "invalid value 'sobel' for '--gradient"),
        (&["render", "--volume", "/nonexistent/head.nrrd", "--out", out], "/nonexistent/head.nrrd"),
        (&["render", "--volume", "builtin:teapot", "--out", out], "unknown builtin 'teapot'"),
        (&["render", "--tf", "rainbow", "--out", out], "unknown transfer function 'rainbow'"),
        (&["render", "--depth-bits", "12", "--out", out], "invalid value '12' for '--depth-bits"),
        (&["render", "--step", "0", "--out", out], "--step 0"),
        (&["eval", "reproject", "--frame-scale", "3", "--plot", out], "'3' is not a frame scale from 1 to 2"),
        (&["eval", "reproject", "--heuristics", "entry,deepest", "--plot", out], "unknown depth heuristic 'deepest'"),
        (&["eval", "render", "--steps", "1,0", "--plot", out], "'0' is not a step in voxels from 1/16 to 16"),
        (&["bench", "render", "--simd", "avx2,neon"], "unknown SIMD path 'neon'"),
        (&["bench", "link", "--latencies=0,-5"], "'-5' is not a number from 0 to 1e6"),
        (&["bench", "reproject", "--sizes", "64x48,8x8"], "size 8x8 out of range"),
        (&["serve", "--color-codec", "jpeg:0"], "jpeg quality '0' must be 1 to 100"),
        (&["serve", "--color-codec", "h264"], "'h264' is not built yet"),
        (&["demo", "--color-codec", "gif"], "unknown color codec 'gif'"),
        (
            &["bench", "peer", "--volume", "builtin:sphere:16", "--python", "/nonexistent/python3", "--out", peer],
            "cannot run /nonexistent/python3 (--python)",
        ),
    ];
    for (args, needle) in cases {
        let o = voxwarp(args);
        assert!(!o.status.success(), "{args:?} should fail");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "{args:?}: stderr lacks '{needle}':\n{err}");
        assert!(!err.contains("panicked"), "{args:?} panicked:\n{err}");
    }
    assert!(!out_png.exists(), "a failed run must not leave an output file");
}

#[test]
fn every_subcommand_has_help() {
    for args in [&["--help"][..], &["render", "--help"]] {
        let o = voxwarp(args);
        assert!(o.status.success());
        assert!(String::from_utf8_lossy(&o.stdout).contains("Usage"));
    }
}

/// Every markdown table in `out` has as many cells in each row as in its header (a column added
/// to the rows but not the header shifts every value under the wrong name).
fn tables_are_rectangular(out: &str) {
    let mut header: Option<(usize, &str)> = None;
    for line in out.lines() {
        if !line.starts_with('|') {
            header = None;
            continue;
        }
        let cells = line.trim_end().trim_end_matches('|').matches('|').count();
        match header {
            None => header = Some((cells, line)),
            Some((n, h)) => assert_eq!(cells, n, "a row of {cells} cells under a header of {n}:\n{h}\n{line}"),
        }
    }
}

#[test]
fn eval_reproject_reports_speed_against_error() {
    let dir = scratch("eval");
    let json = dir.join("e.json");
    let plot = dir.join("e.png");
    let o = voxwarp(&[
        "eval",
        "reproject",
        "--volume",
        "builtin:sphere:32",
        "--tf",
        "iso,translucent",
        "--angles",
        "2,20",
        "--heuristics",
        "entry,relative-threshold",
        "--width",
        "64",
        "--height",
        "48",
        "--json",
        json.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("| volume | tf | heuristic | method |"), "no markdown table:\n{stdout}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2 * 2 * 2 * 2, "tf × heuristic × method × angle");
    for r in runs {
        for key in ["volume", "tf", "heuristic", "method", "angle_deg", "psnr_db", "ssim", "holes_fraction", "ms"] {
            assert!(r.get(key).is_some(), "key {key} missing in {r}");
        }
        let (psnr, holes) = (r["psnr_db"].as_f64().unwrap(), r["holes_fraction"].as_f64().unwrap());
        assert!(psnr > 10.0 && (0.0..=1.0).contains(&holes), "{r}");
    }
    // Warping further is harder: at 20° the thesis method leaves more holes than at 2°.
    let holes = |ang: f64| {
        runs.iter()
            .find(|r| r["angle_deg"] == ang && r["method"] == "points" && r["tf"] == "iso" && r["heuristic"] == "entry")
            .unwrap()["holes_fraction"]
            .as_f64()
            .unwrap()
    };
    assert!(holes(20.0) > holes(2.0));
    assert!(v.get("machine").is_some() && v.get("version").is_some());
    let img = image::open(&plot).unwrap().to_rgb8();
    assert!(img.width() > 100 && img.pixels().any(|p| p.0 != [255, 255, 255]), "plot is blank");
}

/// `eval reproject --frame-scale 2` renders the source frames 2× denser per side than the
/// target: four times the pixels, so well over twice the bytes on the wire (the crop and the
/// codecs keep it under four), and still a sane warp.
#[test]
fn eval_reproject_renders_denser_source_frames_with_frame_scale() {
    let dir = scratch("eval-frame-scale");
    let run = |scale: &str| {
        let json = dir.join(format!("e{scale}.json"));
        let args = format!(
            "eval reproject --volume builtin:sphere:32 --tf iso --angles 20 --heuristics entry --methods points \
             --width 64 --height 48 --frame-scale {scale} --json {} --plot {}",
            json.display(),
            dir.join("e.png").display()
        );
        let o = voxwarp(&args.split_whitespace().collect::<Vec<_>>());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        assert_eq!(v["frame_scale"].as_f64(), Some(scale.parse().unwrap()), "{v}");
        let r = v["runs"][0].clone();
        assert!(r["psnr_db"].as_f64().unwrap() > 10.0, "{r}");
        r["bytes"].as_f64().unwrap()
    };
    let (bytes1, bytes2) = (run("1"), run("2"));
    assert!(bytes2 > 2.0 * bytes1, "{bytes2} bytes at 2x against {bytes1}");
}

/// `eval render`: each step with and without pre-integration against a step-1/16 render. On a
/// smooth volume with a sharp TF, pre-integration is what it is for: at step 2 it is ≥ 6 dB closer
/// to the reference and ≥ 6 dB more stable under a ½° turn than sampling at the same step
/// (measured 41.7 against 31.2 dB, and 50.2 against 30.5 dB, at this size).
#[test]
fn eval_render_shows_what_preintegration_buys() {
    let dir = scratch("eval-render");
    let (json, plot) = (dir.join("r.json"), dir.join("r.png"));
    let o = voxwarp(&[
        "eval",
        "render",
        "--volume",
        "builtin:sphere:48",
        "--tf",
        "iso",
        "--shading",
        "off",
        "--steps",
        "4,2",
        "--width",
        "96",
        "--height",
        "64",
        "--json",
        json.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("| volume | tf | step | sampling |"));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4, "2 steps × 2 samplings");
    for r in runs {
        for key in ["volume", "tf", "step", "preintegrated", "psnr_db", "ssim", "ms", "samples", "stability_db"] {
            assert!(r.get(key).is_some(), "key {key} missing in {r}");
        }
    }
    let get = |step: f64, pre: bool, key: &str| {
        runs.iter().find(|r| r["step"] == step && r["preintegrated"] == pre).unwrap()[key].as_f64().unwrap()
    };
    assert!(get(2.0, true, "psnr_db") >= get(2.0, false, "psnr_db") + 6.0, "{runs:?}");
    assert!(get(2.0, true, "stability_db") >= get(2.0, false, "stability_db") + 6.0, "{runs:?}");
    assert!(get(4.0, false, "samples") < get(2.0, false, "samples"));
    assert!(v["reference_stability"][0]["stability_db"].as_f64().unwrap() > 40.0);
    assert!(image::open(&plot).is_ok());
}

/// Each normal estimator is judged against its own supersampled render, and says which it is.
#[test]
fn eval_render_judges_each_gradient_against_its_own_reference() {
    let dir = scratch("eval-render-gradient");
    let (json, plot) = (dir.join("r.json"), dir.join("r.png"));
    let plot_arg = plot.to_str().unwrap();
    let v = voxwarp_json(
        &[
            "eval",
            "render",
            "--volume",
            "builtin:marschner-lobb:32",
            "--tf",
            "iso",
            "--steps",
            "1",
            "--width",
            "64",
            "--height",
            "48",
            "--preintegrated",
            "off",
            "--gradient",
            "central,smooth",
            "--plot",
            plot_arg,
        ],
        &json,
    );
    let runs = v["runs"].as_array().unwrap();
    let names: Vec<&str> = runs.iter().map(|r| r["gradient"].as_str().unwrap()).collect();
    assert_eq!(names, ["central", "smooth"], "{runs:?}");
    let refs: Vec<&str> =
        v["reference_stability"].as_array().unwrap().iter().map(|r| r["gradient"].as_str().unwrap()).collect();
    assert_eq!(refs, ["central", "smooth"]);
    // Different normals, so different lit images: neither run can be the other's reference.
    assert!(runs.iter().all(|r| r["psnr_db"].as_f64().unwrap().is_finite()), "{runs:?}");
    let r = voxwarp_json(
        &[
            "render",
            "--volume",
            "builtin:sphere:24",
            "--shading",
            "--gradient",
            "smooth",
            "--width",
            "32",
            "--height",
            "24",
            "--out",
            dir.join("s.png").to_str().unwrap(),
        ],
        &dir.join("s.json"),
    );
    assert_eq!(r["gradient"], "smooth");
}

#[test]
fn bench_reproject_prints_per_eye_timings() {
    let dir = scratch("bench-rp");
    let json = dir.join("b.json");
    let o = voxwarp(&[
        "bench",
        "reproject",
        "--volume",
        "builtin:sphere:32",
        "--sizes",
        "64x48,96x64",
        "--resolve",
        "full,color",
        "--frames",
        "3",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("ms/eye median"));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 8, "2 sizes × 2 methods × 2 resolves");
    let resolves: std::collections::BTreeSet<&str> = runs.iter().map(|r| r["resolve"].as_str().unwrap()).collect();
    assert_eq!(resolves, ["color", "full"].into());
    // A list flag names the value it refuses.
    let bad = voxwarp(&["bench", "reproject", "--resolve", "full,colour"]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("'colour' for '--resolve"));
    for r in runs {
        for key in ["backend", "method", "width", "height", "ms_per_eye_median", "ms_per_eye_p99"] {
            assert!(r.get(key).is_some(), "key {key} missing");
        }
        assert!(r["ms_per_eye_p99"].as_f64().unwrap() >= r["ms_per_eye_median"].as_f64().unwrap());
    }
}

#[test]
fn bench_codec_and_link_print_tables_and_json() {
    let dir = scratch("bench-net");
    let codec_json = dir.join("c.json");
    let o = voxwarp(&[
        "bench",
        "codec",
        "--volume",
        "builtin:sphere:32",
        "--width",
        "96",
        "--height",
        "64",
        "--reps",
        "1",
        "--json",
        codec_json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&codec_json).unwrap()).unwrap();
    let runs = v["runs"].as_array().unwrap();
    // 8-bit depth has a fifth depth row: the scalar encoder, timed beside the lane one.
    assert_eq!(runs.len(), 3 * (4 + 5), "views × (color + depth codecs)");
    for view in ["far", "default", "near"] {
        let bytes = |codec: &str| {
            let r = runs.iter().find(|r| r["view"] == view && r["codec"] == codec).unwrap();
            r["compressed_bytes"].as_u64().unwrap()
        };
        assert_eq!(bytes("med+snappy"), bytes("med+snappy-scalar"), "{view}: one stream, two encoders");
    }
    // Lossy JPEG reports its PSNR against the lossless colour; the others are exact.
    for r in runs.iter().filter(|r| r["codec"] == "jpeg:85") {
        assert!(r["psnr_db"].as_f64().unwrap() > 25.0, "{r}");
    }
    for r in runs {
        for key in ["codec", "buffer", "view", "ratio", "compress_mb_per_s", "decompress_mb_per_s"] {
            assert!(r.get(key).is_some(), "{key} missing");
        }
        if r["codec"] == "raw" {
            assert_eq!(r["ratio"], 1.0);
        }
    }
    let link_json = dir.join("l.json");
    let o = voxwarp(&[
        "bench",
        "link",
        "--volume",
        "builtin:sphere:32",
        "--latencies",
        "0,40",
        "--bandwidths",
        "0",
        "--seconds",
        "0.5",
        "--size",
        "48x32",
        "--json",
        link_json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&link_json).unwrap()).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4, "2 latencies × rate control on and off");
    for r in runs {
        assert!(r["frames_rendered_per_s"].as_f64().unwrap() > 1.0, "{r}");
        assert!(r["frames_received_per_s"].as_f64().unwrap() > 1.0, "{r}");
        for key in ["mbit_used", "pairs_per_s", "psnr_db", "received_per_rendered", "age_ms_p50", "rate_control"] {
            assert!(r.get(key).is_some(), "{key} missing in {r}");
        }
        // JPEG at quality 85 against the lossless render of the same pose.
        assert!(r["psnr_db"].as_f64().unwrap() > 30.0, "{r}");
    }
    assert!(runs.iter().any(|r| r["rate_control"] == true && r["rate"]["window"].as_u64().is_some()));
}

/// `bench manager` prints the hand-over figures the resources tests no longer time: one per
/// round, as markdown and JSON.
#[test]
fn bench_manager_prints_hand_over_figures() {
    let dir = scratch("bench-manager");
    let v = voxwarp_json(&["bench", "manager", "--servers", "1", "--rounds", "2"], &dir.join("m.json"));
    assert_eq!(v["handover_ms"].as_array().unwrap().len(), 2, "{v}");
    assert_eq!(v["first_served_ms"].as_array().unwrap().len(), 1, "{v}");
    assert!(v["handover_ms_p50"].as_f64().unwrap() > 0.0, "{v}");
}

/// Under a capped link and `--max-mbit`, the display keeps its vsync clock: the 135 vsyncs of
/// 1.5 s at 90 Hz all come, most of them displayed, while the server trades quality for rate.
#[test]
fn a_rate_controlled_demo_keeps_its_vsyncs() {
    let out = scratch("demo-rate");
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args([
            "demo",
            "--headless",
            "--volume",
            "builtin:occluder:48",
            "--tf",
            "iso",
            "--seconds",
            "1.5",
            "--size",
            "96x64",
            "--latency",
            "100",
            "--bandwidth",
            "2",
            "--color-codec",
            "jpeg:90",
            "--max-mbit",
            "1.5",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let shown = r["displayed_frames"].as_u64().unwrap() + r["missed_vsyncs"].as_u64().unwrap();
    assert!((135..=150).contains(&shown), "1.5 s at 90 Hz is 135 vsyncs, saw {shown}");
    assert!(r["displayed_frames"].as_u64().unwrap() >= 100, "{r}");
    for bad in ["0", "-3", "nan"] {
        let flag = format!("--max-mbit={bad}");
        let o = voxwarp(&["demo", "--headless", &flag, "--seconds", "0.1"]);
        assert!(!o.status.success(), "--max-mbit {bad} was taken");
        assert!(String::from_utf8_lossy(&o.stderr).contains("max-mbit"), "{}", String::from_utf8_lossy(&o.stderr));
    }
}

#[test]
fn serve_refuses_a_public_bind_without_a_token() {
    let o = voxwarp(&["serve", "--bind", "0.0.0.0:0", "--volume", "builtin:sphere:16"]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("requires a shared token"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = voxwarp(&["serve", "--volume", "/nonexistent.nrrd"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent.nrrd"));
}

#[test]
fn bench_render_follows_the_protocol_keys() {
    let dir = scratch("bench-render");
    let json = dir.join("r.json");
    let o = voxwarp(&[
        "bench",
        "render",
        "--volume",
        "builtin:sphere:32",
        "--width",
        "64",
        "--height",
        "48",
        "--frames",
        "3",
        "--reference-frames",
        "1",
        "--simd",
        "scalar",
        "--threads",
        "1,2",
        "--step",
        "0.5",
        "--termination",
        "0.95",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert!(runs.iter().all(|r| r["step"] == 0.5 && r["termination"] == 0.95), "{v}");
    assert_eq!(runs.len(), 2 * (1 + 2), "interp × (reference + thread counts)");
    for r in runs {
        for key in [
            "backend",
            "simd",
            "threads",
            "interp",
            "volume",
            "width",
            "height",
            "frames",
            "ms_per_frame_mean",
            "ms_per_frame_median",
            "samples_per_second",
            "covered_fraction",
            "parallel_efficiency",
        ] {
            assert!(r.get(key).is_some(), "{key} missing");
        }
        assert!(r["covered_fraction"].as_f64().unwrap() > 0.05);
        assert!(r["samples_per_second"].as_f64().unwrap() > 0.0);
    }
    assert!(v["resident_bytes"].as_u64().unwrap() > 0);
}

/// `bench render --cubes off,on` times the plain layout and the voxel cubes side by side, and
/// says which run used which (only trilinear samples read them), and what they took: 8 bytes a
/// voxel.
#[test]
fn bench_render_compares_the_voxel_cubes_with_the_plain_layout() {
    let dir = scratch("bench-cubes");
    let json = dir.join("cubes.json");
    let o = voxwarp(&[
        "bench",
        "render",
        "--volume",
        "builtin:sphere:32",
        "--width",
        "48",
        "--height",
        "32",
        "--frames",
        "2",
        "--no-reference",
        "--simd",
        "scalar",
        "--threads",
        "1",
        "--interp",
        "nearest,trilinear",
        "--cubes",
        "off,on",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let cubes: Vec<_> = v["runs"].as_array().unwrap().iter().map(|r| r["voxel_cubes"].clone()).collect();
    // Nearest samples read single voxels, so only the trilinear run holds cubes.
    let (no, yes) = (serde_json::json!(false), serde_json::json!(true));
    assert_eq!(cubes, [no.clone(), no.clone(), no, yes], "{v}");
    assert_eq!(v["cubes_bytes"].as_u64(), Some(8 * 32 * 32 * 32), "{v}");
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("| plain |") && table.contains("| cubes |"), "{table}");
}

/// A SIMD path this CPU lacks is left out by name, never timed as scalar under its name.
#[cfg(target_arch = "x86_64")]
#[test]
fn bench_render_leaves_out_simd_paths_this_cpu_lacks() {
    let lacks: Vec<&str> = [("avx512", "avx512bw"), ("avx2", "avx2")]
        .into_iter()
        .filter(|(_, feature)| match *feature {
            "avx512bw" => !std::arch::is_x86_feature_detected!("avx512bw"),
            _ => !std::arch::is_x86_feature_detected!("avx2"),
        })
        .map(|(p, _)| p)
        .collect();
    let Some(&path) = lacks.first() else {
        println!("SKIP: this CPU runs every vector path");
        return;
    };
    let o = voxwarp(&[
        "bench",
        "render",
        "--volume",
        "builtin:sphere:16",
        "--width",
        "32",
        "--height",
        "32",
        "--frames",
        "1",
        "--no-reference",
        "--interp",
        "nearest",
        "--threads",
        "1",
        "--simd",
        &format!("{path},scalar"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(err.contains(&format!("skipping SIMD path {path}: this CPU lacks it")), "{err}");
    assert!(!out.contains(&format!("| {path} |")), "{path} was timed:\n{out}");
    assert!(out.contains("| scalar |"), "{out}");
    let o = voxwarp(&["bench", "render", "--volume", "builtin:sphere:16", "--frames", "1", "--simd", path]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("supports none of these paths"));
}

/// `bench render --lane-refill off,on` times both in one run and says, per row, whether lanes
/// refill and how many of them marched; the reference row has neither.
#[test]
fn bench_render_times_whole_packets_against_lane_refill() {
    let dir = scratch("refill");
    let v = voxwarp_json(
        &[
            "bench",
            "render",
            "--volume",
            "builtin:marschner-lobb:32",
            "--frames",
            "2",
            "--reference-frames",
            "1",
            "--width",
            "64",
            "--height",
            "48",
            "--threads",
            "1",
            "--simd",
            "scalar",
            "--interp",
            "trilinear",
            "--lane-refill",
            "off,on",
        ],
        &dir.join("r.json"),
    );
    let runs = v["runs"].as_array().unwrap();
    let cpu: Vec<_> = runs.iter().filter(|r| r["backend"] == "cpu").collect();
    let refill: Vec<_> = cpu.iter().map(|r| r["lane_refill"].as_bool().unwrap()).collect();
    assert_eq!(refill, [false, true], "{runs:?}");
    for r in &cpu {
        let busy = r["lane_occupancy"].as_f64().unwrap();
        // One lane on the scalar path: it marches at every step it takes.
        assert!((busy - 1.0).abs() < 1e-9, "{r}");
    }
    let reference = runs.iter().find(|r| r["backend"] == "reference").unwrap();
    assert!(reference["lane_refill"].is_null() && reference["lane_occupancy"].is_null(), "{reference}");
    let bad = voxwarp(&["bench", "render", "--lane-refill", "sometimes"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("invalid value 'sometimes' for '--lane-refill"));
}

#[test]
fn demo_falls_back_to_headless_and_reports() {
    let dir = scratch("demo");
    let out = dir.join("demo");
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args([
            "demo",
            "--volume",
            // Off-centre blocks: each view of them differs (a centred sphere would look the
            // same from everywhere, and prove nothing about the warp).
            "builtin:occluder:48",
            "--tf",
            "iso",
            "--seconds",
            "1.5",
            "--size",
            "96x64",
            "--latency",
            "200",
            // Without prediction the stale frame is 200 ms behind, and only the warp catches up.
            "--predict",
            "off",
            "--out",
        ])
        .arg(&out)
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("falling back to headless"));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    for key in [
        "displayed_frames",
        "missed_vsyncs",
        "vsync_hz",
        "frame_age_ms",
        "server_fps",
        "display_fps",
        "latency_ms",
        "psnr_db",
        "psnr_no_reprojection_db",
        "holes_fraction",
    ] {
        assert!(r.get(key).is_some(), "report lacks {key}");
    }
    // The report's counts are the frame log's.
    let log = frames_log(&out);
    assert_eq!(log.len() as u64, r["displayed_frames"].as_u64().unwrap() + r["missed_vsyncs"].as_u64().unwrap());
    assert!(log.iter().all(|v| v["shown"] == "mono" && v["right"].is_null()));
    let shown = r["displayed_frames"].as_u64().unwrap() + r["missed_vsyncs"].as_u64().unwrap();
    // Displayed plus missed covers the 135 vsyncs of 1.5 s at 90 Hz (a last overrun may add a few).
    assert!((135..=150).contains(&shown), "1.5 s at 90 Hz is 135 vsyncs, saw {shown}");
    // Frames are at least as old as the simulated round trip.
    assert!(r["frame_age_ms"]["p50"].as_f64().unwrap() >= 200.0);
    // Reprojection beats showing the frames stale by at least 3 dB (measured: 20.5 against
    // 13.9 dB on this machine).
    let (warped, stale) =
        (r["psnr_db"]["p50"].as_f64().unwrap(), r["psnr_no_reprojection_db"]["p50"].as_f64().unwrap());
    assert!(warped >= stale + 3.0, "reprojected {warped:.1} dB, stale {stale:.1} dB");
    assert!(out.join("strip.png").exists());
    let strip = image::open(out.join("strip.png")).unwrap();
    assert_eq!((strip.width(), strip.height()), (96 * 3, 64));
}

#[test]
fn view_connects_to_a_running_serve() {
    let dir = scratch("view");
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let addr = format!("127.0.0.1:{port}");
    let mut server = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["serve", "--bind", &addr, "--volume", "builtin:occluder:48", "--tf", "iso", "--no-announce"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while std::net::TcpStream::connect(&addr).is_err() {
        if start.elapsed().as_secs() > 30 {
            panic!("timed out: serve did not start listening");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let out = dir.join("view");
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["view", "--connect", &addr, "--mode", "headless", "--seconds", "1", "--size", "64x48", "--tf", "iso"])
        .args([
            "--volume",
            "builtin:occluder:48",
            "--latency",
            "300",
            "--predict",
            "off",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    // The same server, head-tracked stereo on the built-in wall.
    let wall_out = dir.join("wall");
    let w = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["view", "--connect", &addr, "--mode", "powerwall", "--headless", "--seconds", "1", "--size", "64x48"])
        .args(["--tf", "iso", "--volume", "builtin:occluder:48", "--out", wall_out.to_str().unwrap()])
        .output()
        .unwrap();
    let _ = server.kill();
    let _ = server.wait();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(w.status.success(), "{}", String::from_utf8_lossy(&w.stderr));
    let wr: serde_json::Value = serde_json::from_slice(&std::fs::read(wall_out.join("report.json")).unwrap()).unwrap();
    assert_eq!(wr["stereo"]["eye_timestamp_mismatches"], 0, "{wr}");
    assert_eq!(wr["vsync_hz"], 120.0);
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(r["displayed_frames"].as_u64().unwrap() >= 80, "{r}");
    assert!(r["pairs_received"].as_u64().unwrap() > 0);
    // Off-centre blocks, 300 ms, no prediction: the warp must beat the stale frames by 3 dB
    // (measured +4.6 and +4.8 dB here; at 200 ms only +2.9 to +3.4, too close to call).
    let (warped, stale) =
        (r["psnr_db"]["p50"].as_f64().unwrap(), r["psnr_no_reprojection_db"]["p50"].as_f64().unwrap());
    assert!(warped >= stale + 3.0, "reprojected {warped:.1} dB, stale {stale:.1} dB");
}

/// Pose prediction on the demo's walk: the request's pose, extrapolated over the measured
/// round trip, is much nearer the pose seen when its frame is shown than the pose the request
/// was made at; and the warp each vsync still needs shrinks with it.
#[test]
fn prediction_shortens_the_warp() {
    let dir = scratch("predict");
    let run = |predict: &str| {
        let out = dir.join(predict);
        let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
            .args(["demo", "--headless", "--volume", "builtin:sphere:32", "--tf", "iso", "--seconds", "3"])
            .args(["--size", "96x64", "--latency", "150", "--predict", predict, "--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(out.join("report.json")).unwrap()).unwrap()
    };
    let (on, off) = (run("auto"), run("off"));
    let p = &on["prediction"];
    // The horizon is the measured round trip (150 ms simulated, plus a render) plus a vsync.
    let h = p["horizon_ms"]["p50"].as_f64().unwrap();
    assert!((150.0..400.0).contains(&h), "horizon {h} ms");
    let q = |v: &serde_json::Value, k: &str| v[k]["p95"].as_f64().unwrap();
    let (err, motion) = (q(p, "error_deg"), q(p, "unpredicted_deg"));
    assert!(p["scored"].as_u64().unwrap() > 50, "{p}");
    // The walk turns at 12 °/s plus a ±8° head turn at 0.7 Hz (up to 47 °/s and 155 °/s²).
    // Over ~250 ms a constant-velocity fit cannot follow the turn's reversals (it overshoots
    // by up to a·h²/2 ≈ 5°), so it removes most of the fast motion, the p95, and about half of
    // the median (README: p95 7.2° → 2.4°, p50 3.4° → 1.6° at 100 ms).
    assert!(motion > 2.0 && err < 0.6 * motion, "prediction error p95 {err:.2}° against {motion:.2}° of motion");
    assert!(p["error_deg"]["p50"].as_f64().unwrap() < 0.8 * p["unpredicted_deg"]["p50"].as_f64().unwrap(), "{p}");
    assert!(q(p, "error_mm").is_finite());
    assert_eq!(off["prediction"]["predict"], "off");
    let (w_on, w_off) = (q(&on, "warp_deg"), q(&off, "warp_deg"));
    // The warp also covers how long a frame stays on screen (no prediction can), so it shrinks
    // less than the prediction error: here to about two thirds.
    assert!(w_on < 0.8 * w_off, "warp p95 with prediction {w_on:.2}° against {w_off:.2}° without");
}

/// `frames.jsonl` of a run, one value per vsync.
fn frames_log(out: &std::path::Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("frames.jsonl")).expect("the run wrote frames.jsonl");
    text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// Two servers, one per eye, whose links jitter with different seeds and the right one 30 %
/// slower: the lockstep keeps them on the same requests. Judged from `frames.jsonl` alone.
///
/// What the check catches: a matcher that paired each server's newest frame (the per-server
/// `latest()` the stereo loop once used) shows eyes of different requests whenever the slower
/// server lags, which is most vsyncs here; those records have `left != right` and fail the
/// mismatch assertion. The unit test `a_broken_matcher_fails_the_match_check` (in
/// `viewer::core::session`) shows that check failing on such a pair.
#[test]
fn two_unequal_servers_show_matched_pairs() {
    let dir = scratch("lockstep");
    let out = dir.join("run");
    let r = powerwall(
        &["--servers", "2", "--slowdown-right", "0.3", "--seconds", "6", "--latency", "80", "--jitter", "0.2"],
        &out,
    );
    let log = frames_log(&out);
    assert!(log.len() >= 600, "6 s at 120 Hz: {}", log.len());
    let mismatches = log.iter().filter(|v| !v["left"].is_null() && v["left"] != v["right"]).count();
    assert_eq!(mismatches, 0);
    // A matched pair at most one request old: fresh, and both eyes of the same request.
    let matched = log.iter().filter(|v| v["fresh"] == true && !v["left"].is_null() && v["left"] == v["right"]).count();
    let frac = matched as f64 / log.len() as f64;
    // The target is 95 % on an idle box (the README measures 98.6 %); tests share the two
    // cores with each other here, which lags both servers by uneven amounts, so 90 %.
    assert!(frac >= 0.90, "matched fraction {frac:.3}");
    assert_eq!(r["stereo"]["mismatches"], 0);
    assert!((r["stereo"]["matched_fraction"].as_f64().unwrap() - frac).abs() < 1e-9, "the report is the log's");
    // Both servers rendered every request shown: ids of left and right advance together.
    let ids: Vec<u64> = log.iter().filter_map(|v| v["left"]["request"].as_u64()).collect();
    assert!(ids.windows(2).all(|w| w[0] <= w[1]), "requests shown never go back");
    assert!(ids.last().unwrap() - ids[0] > 50, "the pairs kept coming: {} .. {}", ids[0], ids.last().unwrap());
}

fn powerwall(args: &[&str], out: &std::path::Path) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["demo", "--mode", "powerwall", "--volume", "builtin:sphere:32", "--tf", "iso", "--size", "96x64"])
        .args(args)
        .arg("--out")
        .arg(out)
        .env_remove("DISPLAY")
        .output()
        .unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap()
}

#[test]
fn powerwall_pairs_never_mix_timestamps_with_one_or_two_servers() {
    let dir = scratch("powerwall");
    for servers in ["1", "2"] {
        let r = powerwall(
            &["--servers", servers, "--seconds", "2", "--latency", "60", "--jitter", "0.5"],
            &dir.join(servers),
        );
        let st = &r["stereo"];
        assert_eq!(st["eye_timestamp_mismatches"], 0, "{servers} server(s): {st}");
        assert_eq!(st["mismatches"], 0, "{servers} server(s): {st}");
        assert_eq!(st["eye_order_violations"], 0, "{st}");
        // Checked from outside, in the frames log: frame-sequential shows left on even vsyncs,
        // and every vsync's two eyes come from one instant.
        let log = frames_log(&dir.join(servers));
        for v in log.iter().filter(|v| v["missed"] == false && !v["left"].is_null()) {
            let even = v["vsync"].as_u64().unwrap() % 2 == 0;
            assert_eq!(v["shown"], if even { "left" } else { "right" }, "{v}");
            assert_eq!(v["left"], v["right"], "{v}");
        }
        assert_eq!(st["output"], "frame-sequential");
        assert_eq!(r["vsync_hz"], 120.0, "frame-sequential runs at 120 Hz");
        assert!(
            st["frame_age_ms_left"]["p50"].as_f64().unwrap() >= 60.0
                && st["frame_age_ms_right"]["p50"].as_f64().unwrap() >= 60.0
        );
        assert!(st.get("unmatched_pairs").is_some());
        // 240 vsyncs in 2 s at 120 Hz; tests run side by side, so allow for missed ones.
        assert!(r["displayed_frames"].as_u64().unwrap() >= 120, "{r}");
        assert!(r["psnr_db"]["p50"].as_f64().unwrap() > 18.0, "{r}");
        // The two eyes see the volume from different positions.
        let (l, rt) = (
            image::open(dir.join(servers).join("left.png")).unwrap(),
            image::open(dir.join(servers).join("right.png")).unwrap(),
        );
        assert_ne!(l.as_bytes(), rt.as_bytes());
    }
    // Frame packing from a wall configuration: side by side puts two half-width eyes into the
    // output's size, as a packed-stereo projector takes them.
    let wall = concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/walls/wall.toml");
    let r = powerwall(&["--config", wall, "--seconds", "1"], &dir.join("sbs"));
    assert_eq!(r["stereo"]["output"], "side-by-side");
    let packed = image::open(dir.join("sbs").join("packed.png")).unwrap();
    assert_eq!((packed.width(), packed.height()), (96, 64));
    let left = image::open(dir.join("sbs").join("left.png")).unwrap();
    assert_eq!((left.width(), left.height()), (48, 64));
    assert!(frames_log(&dir.join("sbs")).iter().all(|v| v["shown"] == "both" || v["left"].is_null()));
}

#[test]
fn bad_wall_configurations_are_refused_with_reasons() {
    let dir = scratch("walls");
    let cases = [
        ("[screen]\nlower_left = [0,0,0]\nlower_right = [0,0,0]\nupper_left = [0,1,0]\nresolution = [64,64]\n", "distinct"),
        ("[screen]\nlower_left = [0,0,0]\nlower_right = [1,0,0]\nupper_left = [0.5,1,0]\nresolution = [64,64]\n", "right angles"),
        ("[screen]\nlower_left = [0,0,0]\nlower_right = [1,0,0]\nupper_left = [0,1,0]\nresolution = [64,64]\n[stereo]\noutput = \"anaglyph\"\n", "anaglyph"),
        ("[screen]\nlower_left = [0,0,0]\n", "bad wall configuration"),
    ];
    for (i, (text, needle)) in cases.iter().enumerate() {
        let p = dir.join(format!("w{i}.toml"));
        std::fs::write(&p, text).unwrap();
        let o = voxwarp(&["demo", "--mode", "powerwall", "--config", p.to_str().unwrap(), "--seconds", "1"]);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "case {i}: {err}");
    }
}

#[test]
fn powerwall_replays_a_recorded_dtrack_trace() {
    let dir = scratch("trace");
    let trace = concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/traces/walk.trace");
    let r = powerwall(&["--trace", &format!("file:{trace}"), "--seconds", "1.5", "--latency", "40"], &dir.join("t"));
    assert_eq!(r["stereo"]["eye_timestamp_mismatches"], 0);
    assert!(r["displayed_frames"].as_u64().unwrap() >= 90);
    let o = voxwarp(&["demo", "--mode", "powerwall", "--trace", "file:/nonexistent.trace", "--seconds", "1"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("/nonexistent.trace"));
    let o = voxwarp(&["demo", "--trace", "udp:127.0.0.1:5000", "--seconds", "1", "--headless"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("need --mode powerwall"));
}

#[test]
fn the_shipped_transfer_function_file_renders() {
    let dir = scratch("tf-file");
    let tf = concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/tf/bone.json");
    let out = dir.join("bone.png");
    let o = voxwarp(&[
        "render",
        "--volume",
        "builtin:nested-spheres:32",
        "--tf",
        tf,
        "--width",
        "48",
        "--height",
        "32",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(image::open(&out).unwrap().to_rgb8().pixels().any(|p| p.0.iter().any(|&c| c > 20)));
    let bad = dir.join("bad.json");
    std::fs::write(&bad, r#"{"points": [[0.5, 2.0, 0, 0, 1]]}"#).unwrap();
    let o = voxwarp(&["render", "--tf", bad.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("bad.json"));
}

/// `--backend gpu` on the real adapter (lavapipe in CI): the image matches the cpu backend's within
/// the GPU tolerance (hardware trilinear), and both GPU benchmarks print their keys.
#[test]
fn gpu_backend_renders_and_benchmarks() {
    let dir = scratch("gpu");
    let render = |backend: &str| {
        let png = dir.join(format!("{backend}.png"));
        let o = voxwarp(&[
            "render",
            "--volume",
            "builtin:marschner-lobb:48",
            "--width",
            "64",
            "--height",
            "48",
            "--backend",
            backend,
            "--out",
            png.to_str().unwrap(),
        ]);
        (o, png)
    };
    let (o, gpu_png) = render("gpu");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    if !o.status.success() && err.contains("no GPU adapter") && std::env::var("CI").map_or(true, |v| v != "true") {
        eprintln!("SKIP: {err}");
        return;
    }
    assert!(o.status.success(), "{err}");
    let (o, cpu_png) = render("cpu");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (a, b) = (image::open(&gpu_png).unwrap().to_rgba8(), image::open(&cpu_png).unwrap().to_rgba8());
    let mse = a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>()
        / a.as_raw().len() as f64;
    let psnr = 10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10();
    assert!(psnr >= 40.0, "gpu vs cpu PSNR {psnr:.1} dB");

    let sphere = ["--volume", "builtin:sphere:32"];
    let v = voxwarp_json(
        &[&["bench", "render", "--backend", "gpu"][..], &sphere, &["--width", "64", "--height", "48", "--frames", "2"]]
            .concat(),
        &dir.join("r.json"),
    );
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2, "one run per filter");
    for r in runs {
        assert_eq!(r["backend"], "gpu");
        assert!(r["ms_per_frame_mean"].as_f64().unwrap() > 0.0);
        assert!(r.get("gpu_pass_ms_median").is_some());
        assert!(r["covered_fraction"].as_f64().unwrap() > 0.05);
    }
    let v = voxwarp_json(
        &[&["bench", "reproject", "--backend", "gpu"][..], &sphere, &["--sizes", "64x48", "--frames", "2"]].concat(),
        &dir.join("rp.json"),
    );
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2, "points and mesh");
    for r in runs {
        assert_eq!(r["backend"], "gpu");
        assert!(r["ms_per_eye_p99"].as_f64().unwrap() >= r["ms_per_eye_median"].as_f64().unwrap());
        assert!(r["upload_ms_median"].as_f64().is_some());
    }
    assert!(v["adapter"].as_str().is_some());
}

/// `eval latency`: one headless run per configuration, each lever alone, all, and all but each,
/// plus reprojection off; the interface's keys; and each lever doing what it is for, on
/// marschner-lobb (whose views differ, unlike a sphere's). PSNR is against ground truth rendered
/// at the displayed pose: a run that showed each frame as it came would score infinity against
/// its own frames, and here scores far less.
#[test]
fn eval_latency_ablates_each_lever_against_ground_truth() {
    let dir = scratch("eval-latency");
    let (json, plot) = (dir.join("latency.json"), dir.join("latency.png"));
    let out = dir.join("runs");
    let v = voxwarp_json(
        &[
            "eval",
            "latency",
            "--volume",
            "builtin:marschner-lobb:32",
            "--tf",
            "iso",
            "--size",
            "128x72",
            "--seconds",
            "2",
            "--latency",
            "150",
            "--plot",
            plot.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        &json,
    );
    assert!(std::fs::metadata(&plot).unwrap().len() > 1000, "a PSNR-over-time plot");
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 11);
    let keys = [
        "predict",
        "guard_band_deg",
        "fill",
        "lighting",
        "psnr_db_p50",
        "psnr_db_p5",
        "ssim_p50",
        "holes_p50",
        "holes_p95",
        "frame_age_ms_p50",
        "warp_deg_p50",
        "ms_per_eye",
        "bytes_per_frame",
    ];
    for r in runs {
        for k in keys {
            assert!(!r[k].is_null(), "run {} lacks {k}: {r}", r["name"]);
        }
    }
    let run = |name: &str| runs.iter().find(|r| r["name"] == name).unwrap_or_else(|| panic!("no run '{name}'"));
    let num = |name: &str, k: &str| run(name)[k].as_f64().unwrap_or_else(|| panic!("{name}: {k}"));
    assert_eq!(run("no reprojection")["reprojection"], false);
    let stale = num("no reprojection", "psnr_db_p50");
    assert!(stale.is_finite() && stale < 40.0, "no reprojection scored {stale} dB: not against its own frames");
    // Prediction shortens the warp (measured to ~0.6×: the walk's motion over the round trip
    // against a constant-velocity fit's error at its turns).
    assert!(num("+ predict", "warp_deg_p50") < 0.8 * num("levers off", "warp_deg_p50"));
    // The walk keeps the volume inside the view, so the auto guard band sees no content past
    // the display's edge and renders no wider (it was 1–2° before it looked at the content);
    // deferred lighting adds the normal buffer.
    assert_eq!(run("+ guard band")["guard_band"], "auto");
    assert_eq!(num("+ guard band", "guard_band_deg"), 0.0, "the volume stays inside the view");
    assert!(num("+ display lighting", "bytes_per_frame") > 1.2 * num("levers off", "bytes_per_frame"));
    assert_eq!(run("+ display lighting")["lighting"], "display");
    // A deferred frame lit at its own pose is close to the truth there.
    assert!(num("+ display lighting", "frame_db_p50") > 30.0);
    // Reprojection with every lever beats showing frames as they come.
    let all = num("all levers", "psnr_db_p50");
    eprintln!("no reprojection {stale:.1} dB, all levers {all:.1} dB");
    assert!(all > stale + 0.5, "all levers {all:.1} dB against {stale:.1} dB (measured +1.4 dB)");
    assert!(num("all levers", "warp_of_truth_db_p50").is_finite());
}

/// The error split's "perfect frame" is lit as the judged frames are: with `--lighting display`
/// it is the truth rendered deferred at the frame's pose and relit by the warp, so on a shaded
/// sphere warped ~6° (300 ms, no prediction) the ceiling rises with the displayed PSNR
/// (measured 22.5 → 25.5 dB, displayed 22.4 → 25.3). Judged by a lit truth warped, as it was,
/// both runs would have the same ceiling, below what the deferred display shows.
#[test]
fn the_error_split_warps_a_perfect_frame_lit_as_the_judged_frames_are() {
    let dir = scratch("split-lighting");
    let split = |lighting: &str| {
        let out = dir.join(lighting);
        let args = format!(
            "demo --headless --volume builtin:sphere:32 --tf iso --seconds 1.5 --size 96x64 --latency 300 \
             --predict off --lighting {lighting}"
        );
        let o = voxwarp_out(&args.split_whitespace().collect::<Vec<_>>(), &out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r = report(&out);
        (r["error_split"]["warp_of_truth_db"]["p50"].as_f64().unwrap(), r["psnr_db"]["p50"].as_f64().unwrap())
    };
    let ((server, _), (display, shown)) = (split("server"), split("display"));
    assert!(display > server + 1.5, "perfect deferred frame {display:.1} dB against a lit one {server:.1} dB");
    assert!(display > shown - 1.0, "ceiling {display:.1} dB under the displayed {shown:.1} dB");
}

fn report(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap()
}

/// `voxwarp serve --bind 127.0.0.1:PORT --no-announce ARGS` on a free port, once it listens;
/// killed when dropped.
struct Serving {
    child: std::process::Child,
    addr: String,
}

impl Drop for Serving {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serving(args: &[&str]) -> Serving {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let mut child = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["serve", "--bind", &addr, "--no-announce"])
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
    assert!(line.contains("listening on"), "serve said {line:?}");
    Serving { child, addr }
}

/// Issue 17, finding 6: a viewer that gets no frame gives up, says why, and writes its report.
#[test]
fn view_gives_up_when_it_gets_no_frame_and_says_why() {
    let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let out = scratch("view-refused");
    let o =
        voxwarp_out(&["view", "--connect", &free.to_string(), "--mode", "headless", "--connect-timeout", "1"], &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("no frame within 1.0 s: nothing listens at that address (connection refused)"), "{err}");
    assert_eq!(report(&out)["failure"], "refused");

    let server = serving(&["--volume", "builtin:sphere:24", "--token", "right"]);
    let out = scratch("view-token");
    let o = voxwarp_out(
        &["view", "--connect", &server.addr, "--token", "wrong", "--mode", "headless", "--connect-timeout", "2"],
        &out,
    );
    drop(server);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("the server refused the token (wrong or missing --token)"), "{err}");
    let r = report(&out);
    assert_eq!((r["failure"].as_str(), r["pairs_received"].as_u64()), (Some("wrong-token"), Some(0)), "{r}");
}

/// `voxwarp ARGS --out DIR`.
fn voxwarp_out(args: &[&str], out: &std::path::Path) -> Output {
    let mut all = args.to_vec();
    all.extend(["--out", out.to_str().unwrap()]);
    voxwarp(&all)
}

/// Issue 17, finding 7: a head on the screen plane has no frustum. Those vsyncs are refused
/// and counted, the last good frame stays, and the run goes on; a head that never leaves the
/// plane ends the run with that reason.
#[test]
fn a_head_on_the_wall_plane_is_refused_for_those_vsyncs_and_never_hangs() {
    let dir = scratch("plane");
    let line = |t: f64, z: f64| format!("{t} 6d 1 [0 1.000][0.0 1200.0 {z} 0 0 0][1 0 0 0 1 0 0 0 1]\n");
    let trace = dir.join("plane.trace");
    let text: String = [(0.0, 2000.0), (0.6, 2000.0), (0.7, 0.0), (1.2, 0.0), (1.3, 2000.0), (3.0, 2000.0)]
        .iter()
        .map(|&(t, z)| line(t, z))
        .collect();
    std::fs::write(&trace, text).unwrap();
    let args = |trace: &std::path::Path| {
        let t = format!("file:{}", trace.display());
        let v: Vec<String> =
            ["demo", "--mode", "powerwall", "--headless", "--trace", &t, "--volume", "builtin:sphere:24"]
                .iter()
                .map(|s| s.to_string())
                .chain(["--seconds", "2", "--size", "128x64", "--connect-timeout", "5"].map(String::from))
                .collect();
        v
    };
    let a = args(&trace);
    let o = voxwarp_out(&a.iter().map(String::as_str).collect::<Vec<_>>(), &dir);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&dir);
    // 0.6 s of 2 s at 120 Hz on the plane (the trace interpolates between samples).
    let refused = r["degenerate_poses"].as_u64().unwrap();
    assert!((60..=90).contains(&refused), "{refused} vsyncs refused");
    assert!(r["displayed_frames"].as_u64().unwrap() >= 230, "{r}");
    assert_eq!(r["stereo"]["mismatches"].as_u64(), Some(0), "{r}");
    assert!(r["psnr_db"]["p50"].as_f64().unwrap() > 30.0, "{r}");

    let always = dir.join("always.trace");
    std::fs::write(&always, [line(0.0, 0.0), line(5.0, 0.0)].concat()).unwrap();
    let mut a = args(&always);
    a.last_mut().unwrap().replace_range(.., "1");
    let o = voxwarp_out(&a.iter().map(String::as_str).collect::<Vec<_>>(), &dir);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    // It gave up at its connect timeout (1 s), by its own clock, instead of waiting on.
    assert!(report(&dir)["waited_s"].as_f64().unwrap() >= 1.0);
    assert!(err.contains("every eye pose had no frustum (is the head on the screen plane?)"), "{err}");
    assert!(report(&dir)["degenerate_poses"].as_u64().unwrap() > 0);
}

/// Finding 8 end to end: `serve --tf FILE` serves; a viewer's own file goes inline, and the
/// server renders with it (its frames match the viewer's local truth under that file, not the
/// server's); `demo --tf FILE` runs.
#[test]
fn custom_transfer_functions_work_remotely_and_in_the_demo() {
    let bone = concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/tf/bone.json");
    let dir = scratch("tf-remote");
    // The viewer's own function: red, and opaque earlier than bone.
    let mine = dir.join("red.json");
    std::fs::write(&mine, r#"{"points": [[0.0, 1, 0, 0, 0], [0.2, 1, 0.1, 0.1, 0.6], [1.0, 1, 0.2, 0.2, 1]]}"#)
        .unwrap();
    let server = serving(&["--volume", "builtin:sphere:24", "--tf", bone]);
    let addr = server.addr.clone();
    let view = |tf: &str, out: &std::path::Path| {
        voxwarp_out(
            &["view", "--connect", &addr, "--tf", tf, "--volume", "builtin:sphere:24", "--mode", "headless"]
                .into_iter()
                .chain(["--seconds", "1", "--size", "96x64", "--predict", "off"])
                .collect::<Vec<_>>(),
            out,
        )
    };
    let (a, b) = (dir.join("mine"), dir.join("bone"));
    let (oa, ob) = (view(mine.to_str().unwrap(), &a), view(bone, &b));
    drop(server);
    for o in [&oa, &ob] {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    // Against its own truth each scores well above what the other function's frames would:
    // red against bone renders of this sphere are 14.7 dB apart; the walk at 100 ms itself
    // scores 29-40 dB (view-dependence of the sharp functions).
    for r in [report(&a), report(&b)] {
        assert!(r["psnr_no_reprojection_db"]["p50"].as_f64().unwrap() > 24.0, "{r}");
    }
    let o = voxwarp_out(
        &["demo", "--tf", bone, "--volume", "builtin:sphere:24", "--headless", "--seconds", "1", "--size", "96x64"],
        &dir.join("demo"),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `view --volume` renders its ground truth as the server says its frames are rendered (the
/// Welcome's look), not with the viewer's defaults: against a server that shades with the
/// smooth gradient at step ½, the report names that look, and the stale frames score against
/// the truth as frames do against their own (measured 31.6 dB p50 at 96×64). The unshaded
/// step-1 truth the viewer rendered before is 22.6 dB from these frames at the same pose, so
/// with it they cannot reach 26.
#[test]
fn view_judges_frames_against_a_truth_rendered_as_their_server_renders() {
    let shaded = ["--shading", "--gradient", "smooth", "--step", "0.5"];
    let server = serving(&[&["--volume", "builtin:sphere:24", "--tf", "iso"][..], &shaded].concat());
    let out = scratch("view-look");
    let o = voxwarp_out(
        &["view", "--connect", &server.addr, "--tf", "iso", "--volume", "builtin:sphere:24", "--mode", "headless"]
            .into_iter()
            .chain(["--seconds", "1", "--size", "96x64", "--predict", "off"])
            .collect::<Vec<_>>(),
        &out,
    );
    drop(server);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    let look = &r["truth_look"];
    assert_eq!(look["gradient"], "Smooth", "{r}");
    assert_eq!(look["step_voxels"].as_f64(), Some(0.5), "{r}");
    assert!(look["shading"]["shininess"].as_u64().is_some(), "{r}");
    assert!(r["psnr_no_reprojection_db"]["p50"].as_f64().unwrap() > 26.0, "{r}");
}

/// TLS end to end with certificates made here: `serve --tls-cert/--tls-key`, `view --ca`; a
/// viewer that does not trust the certificate, or speaks plain TCP, gets no frame.
#[test]
fn serve_and_view_over_tls_with_certificates_made_in_the_test() {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
    let dir = scratch("tls");
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
    let key = KeyPair::generate().unwrap();
    let cert = CertificateParams::new(vec!["127.0.0.1".to_string()]).unwrap().signed_by(&key, &ca).unwrap();
    let stranger = CertifiedIssuer::self_signed(
        CertificateParams::new(Vec::<String>::new()).unwrap(),
        KeyPair::generate().unwrap(),
    )
    .unwrap();
    for (name, pem) in [
        ("ca.pem", ca.pem()),
        ("cert.pem", cert.pem()),
        ("key.pem", key.serialize_pem()),
        ("other.pem", stranger.pem()),
    ] {
        std::fs::write(dir.join(name), pem).unwrap();
    }
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let server = serving(&["--volume", "builtin:sphere:24", "--tls-cert", &p("cert.pem"), "--tls-key", &p("key.pem")]);
    let addr = server.addr.clone();
    let view = |extra: &[&str], out: &str| {
        let mut a = vec!["view", "--connect", &addr, "--mode", "headless", "--seconds", "1", "--size", "64x48"];
        a.extend(["--connect-timeout", "2"]);
        a.extend(extra);
        voxwarp_out(&a, &dir.join(out))
    };
    let ca_pem = p("ca.pem");
    let other_pem = p("other.pem");
    let good = view(&["--ca", &ca_pem], "good");
    let untrusted = view(&["--ca", &other_pem], "untrusted");
    let plain = view(&[], "plain");
    drop(server);
    assert!(good.status.success(), "{}", String::from_utf8_lossy(&good.stderr));
    assert!(report(&dir.join("good"))["pairs_received"].as_u64().unwrap() > 0);
    let err = String::from_utf8_lossy(&untrusted.stderr);
    assert!(!untrusted.status.success() && err.contains("TLS failed"), "{err}");
    assert_eq!(report(&dir.join("untrusted"))["failure"], "tls");
    assert!(!plain.status.success(), "a plain client got frames from a TLS server");
}

/// `--layers`: frames carry the layers asked for through the in-process server to the display
/// (counted in report.json), `render --json` says what auto chose and why, and a count over the
/// cap is refused by name.
#[test]
fn layered_frames_reach_the_display_and_auto_explains_itself() {
    let out = scratch("cli-layers");
    let o = voxwarp(&[
        "demo",
        "--headless",
        "--seconds",
        "1.5",
        "--size",
        "96x64",
        "--volume",
        "builtin:nested-spheres:32",
        "--tf",
        "translucent",
        "--layers",
        "2",
        "--heuristic",
        "auto",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let sampled = r["sampled_frames"].as_u64().unwrap();
    assert!(sampled > 0, "{r}");
    assert_eq!(r["frames_by_layers"], serde_json::json!({ "2": sampled }), "{r}");
    let (json, png) = (out.join("render.json"), out.join("r.png"));
    let render = |tf: &str, flag: &str| {
        let args =
            ["render", "--volume", "builtin:sphere:48", "--tf", tf, flag, "auto", "--width", "96", "--height", "64"];
        voxwarp_json(&[&args[..], &["--out", png.to_str().unwrap()]].concat(), &json)
    };
    for (tf, many) in [("iso", false), ("translucent", true)] {
        let v = render(tf, "--layers");
        let layers = v["layers"].as_u64().unwrap();
        assert_eq!(layers > 1, many, "{tf}: {v}");
        assert!(v["choices"]["layers"]["why"].as_str().unwrap().starts_with(&format!("{layers} layer")), "{v}");
    }
    // --heuristic auto: from the transfer function, said in the JSON and in the headless report.
    for (tf, want) in [("iso", "relative-threshold"), ("translucent", "midpoint")] {
        let v = render(tf, "--heuristic");
        assert_eq!(v["heuristic"], want, "{tf}: {v}");
        assert!(v["choices"]["heuristic"].as_str().unwrap().starts_with(want), "{v}");
    }
    assert_eq!(r["heuristic"], "midpoint", "auto for translucent: {r}");
    assert!(r["heuristic_why"].as_str().unwrap().starts_with("midpoint: translucent"), "{r}");
    // --layers 2 is asked for, not chosen: no frame choices. With auto they arrive, with why.
    assert!(r["frame_choices"].is_null(), "{r}");
    let o = voxwarp(&[
        "demo",
        "--headless",
        "--seconds",
        "1",
        "--size",
        "64x48",
        "--volume",
        "builtin:nested-spheres:32",
        "--tf",
        "translucent",
        "--layers",
        "auto",
        "--depth-bits",
        "auto",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let c = &r["frame_choices"];
    assert!(c["layers"]["why"].as_str().unwrap().contains("layers:"), "{r}");
    assert!(c["depth"]["why"].as_str().unwrap().contains("bits"), "{r}");
    let o = voxwarp(&["render", "--heuristic", "nearest", "--out", out.join("r.png").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("or auto"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = voxwarp(&["render", "--layers", "9", "--out", out.join("r.png").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("expected 1 to 8, or auto"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A 64-step 4D NRRD (step k: a ball of radius 4 + k/8 voxels) played at 10 steps/s on the
/// powerwall, with one stereo server and with one server per eye. From `frames.jsonl`: both
/// eyes of every vsync show one step; the step shown is the one asked for when its frame was
/// requested (display time less the frame's age), within one step of rounding; playing
/// advances. The report's ground truth is rendered at the step shown (a truth of step 0 would
/// not match a ball three voxels larger).
#[test]
fn a_time_series_plays_with_one_step_in_both_eyes() {
    use render_backend::io;
    let dir = scratch("series");
    let steps = render_backend::builtin::growing_ball(24, (0..64).map(|k| 4.0 + k as f64 / 8.0));
    let path = dir.join("ball.nrrd");
    io::save_nrrd_series(&steps, &path).unwrap();
    let fps = 10.0;
    for servers in ["1", "2"] {
        let out = dir.join(servers);
        let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
            .args(["demo", "--mode", "powerwall", "--headless", "--volume", path.to_str().unwrap(), "--tf", "iso"])
            .args(["--size", "96x64", "--seconds", "3", "--latency", "40", "--fps", "10", "--servers", servers])
            .arg("--out")
            .arg(&out)
            .env_remove("DISPLAY")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let log = frames_log(&out);
        let shown: Vec<_> = log.iter().filter(|v| v["missed"] == false && !v["left"].is_null()).collect();
        assert!(shown.len() > 100, "{} vsyncs shown", shown.len());
        let mut seen = std::collections::BTreeSet::new();
        for v in &shown {
            let (l, r) = (&v["left"]["step"], &v["right"]["step"]);
            assert!(l.is_u64() && l == r, "{servers} server(s): the eyes show steps {l} and {r}: {v}");
            let step = l.as_u64().unwrap() as f64;
            let asked_at = v["t_ms"].as_f64().unwrap() - v["age_ms"][0].as_f64().unwrap();
            // The first pair is asked for before the first vsync (t = 0), when playback is at 0.
            let asked = (fps * asked_at / 1e3).floor().max(0.0);
            assert!((step - asked).abs() <= 1.0, "showed step {step}, asked for {asked} at {asked_at:.0} ms: {v}");
            seen.insert(step as u64);
        }
        assert!(seen.len() >= 15, "{servers} server(s): steps shown {seen:?}");
        let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
        let t = &r["time_steps"];
        assert_eq!(t["mixed_vsyncs"], 0, "{t}");
        assert!(t["steps_shown"].as_u64().unwrap() >= 15, "{t}");
        // Measured 46–49 dB; a truth left at step 0 scores below 20 against balls up to 3 voxels larger.
        assert!(r["psnr_db"]["p50"].as_f64().unwrap() > 35.0, "the truth at the step shown: {}", r["psnr_db"]);
    }
}

/// A recorded DTrack trace with a Flystick: the head stands 2 m before the wall; the Flystick
/// grips (button 0) from 0.5 s, turns 40° about the vertical until 1.5 s, lets go at 1.6 s, then clicks
/// button 1 at 1.7 s. The report says one grab, a 40° turn and one transfer-function change;
/// the display, judged against the truth at the displayed pose (the grab included), stays
/// right through the turn, and the image at the end is turned against a run without the grab.
#[test]
fn a_flystick_grabs_and_turns_the_volume_at_the_wall() {
    let dir = scratch("flystick");
    let head = "[0 1.000][0.0 1650.0 2000.0 0 0 0][1 0 0 0 1 0 0 0 1]";
    let mut trace = String::from("# head 6d body 0, Flystick 6df2 id 0\n");
    for i in 0..=300 {
        let t = i as f64 / 30.0;
        let yaw = (40.0 * ((t - 0.5) / 1.0).clamp(0.0, 1.0)).to_radians();
        let (c, s) = (yaw.cos(), yaw.sin());
        let buttons = if (0.5..1.6).contains(&t) {
            1
        } else if (1.7..1.8).contains(&t) {
            2
        } else {
            0
        };
        // Rotation about y, column by column.
        let m = format!("{c:.6} 0 {:.6} 0 1 0 {s:.6} 0 {c:.6}", -s);
        trace.push_str(&format!(
            "{t:.4} 6d 1 {head}\n{t:.4} 6df2 1 1 [0 1.000 6 2][300.0 1200.0 200.0][{m}][{buttons} 0 0]\n"
        ));
    }
    let path = dir.join("grab.trace");
    std::fs::write(&path, trace).unwrap();
    let run = |trace: &str, out: &std::path::Path| {
        powerwall(&["--trace", trace, "--seconds", "2.5", "--latency", "40", "--servers", "1"], out)
    };
    let r = run(path.to_str().unwrap(), &dir.join("grab"));
    let i = &r["interaction"];
    assert_eq!(i["grabs"], 1, "{i}");
    assert!((i["turn_deg"].as_f64().unwrap() - 40.0).abs() < 0.5, "{i}");
    assert_eq!(i["tf_changes"], 1, "{i}");
    // The trace's matrices carry 6 decimals: the grab inherits their error.
    assert!((i["scale"].as_f64().unwrap() - 1.0).abs() < 1e-4, "{i}");
    // Once the grab and the click are over (trace time ≥ 2 s, which display time lags), the
    // frames shown are the server's at the turned pose and the new transfer function: measured
    // 54–56 dB; a display or truth that missed the turn (the volume moves 0.46 m) or the
    // transfer function scores below 25.
    let after: Vec<f64> = r["psnr_over_time"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p[0].as_f64().unwrap() >= 2000.0)
        .filter_map(|p| p[1].as_f64())
        .collect();
    assert!(!after.is_empty() && after.iter().all(|&p| p > 45.0), "after the grab: {after:?}");
    // The same head without the Flystick: the last image differs (the volume stayed put).
    let still: String =
        std::fs::read_to_string(&path).unwrap().lines().filter(|l| !l.contains("6df2")).collect::<Vec<_>>().join("\n");
    std::fs::write(dir.join("still.trace"), still).unwrap();
    let r0 = run(dir.join("still.trace").to_str().unwrap(), &dir.join("still"));
    assert!(r0.get("interaction").is_none_or(|v| v.is_null()), "no Flystick, no interaction: {r0}");
    let (a, b) = (image::open(dir.join("grab/left.png")).unwrap(), image::open(dir.join("still/left.png")).unwrap());
    assert_ne!(a.as_bytes(), b.as_bytes());
}

/// `--frame-scale S` asks the server for frames S times denser per side than the display (the
/// report says so, and a pair costs about S² the bytes: over 2.5× at 2, where the crop and the
/// codec keep it under 4×), and a scale outside 1..=2 is refused with a reason.
#[test]
fn a_denser_frame_is_asked_for_and_reported() {
    let dir = scratch("frame-scale");
    let run = |scale: &str| {
        let out = dir.join(scale);
        let o = voxwarp(&[
            "demo",
            "--headless",
            "--volume",
            "builtin:sphere:32",
            "--tf",
            "iso",
            "--seconds",
            "2",
            "--size",
            "96x64",
            "--frame-scale",
            scale,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        report(&out)
    };
    let (plain, dense) = (run("1"), run("2"));
    assert_eq!(dense["levers"]["frame_scale"], 2.0, "{}", dense["levers"]);
    assert_eq!(plain["levers"]["frame_scale"], 1.0);
    let bytes = |r: &serde_json::Value| r["bytes_per_pair"].as_f64().unwrap();
    assert!(bytes(&dense) > 2.5 * bytes(&plain), "bytes per pair {} at 2× against {}", bytes(&dense), bytes(&plain));
    let o = voxwarp(&["demo", "--headless", "--frame-scale", "3", "--seconds", "0.1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("frame scale from 1 to 2"), "{err}");
}
