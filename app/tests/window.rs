//! The real window under Xvfb: `voxwarp demo --mode desktop` opens it on lavapipe, renders, and
//! a screenshot of the X screen must show the volume (not a blank or uniform image).

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use x11rb::connection::Connection;
use x11rb::protocol::xproto::{ConnectionExt, ImageFormat};

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn xvfb_binary() -> Option<&'static str> {
    ["/usr/bin/Xvfb", "/usr/local/bin/Xvfb"].into_iter().find(|p| Path::new(p).exists())
}

fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

/// Mean and standard deviation of luma over a rectangle of a 32-bit BGRX screenshot.
fn stats(data: &[u8], stride: usize, x0: usize, y0: usize, w: usize, h: usize) -> (f64, f64) {
    let mut v = Vec::with_capacity(w * h);
    for y in y0..y0 + h {
        for x in x0..x0 + w {
            let p = &data[(y * stride + x) * 4..];
            v.push(0.114 * p[0] as f64 + 0.587 * p[1] as f64 + 0.299 * p[2] as f64);
        }
    }
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64;
    (mean, var.sqrt())
}

/// An 800x600 Xvfb on `display`, and a connection to it once it is up.
fn xvfb_on(xvfb: &str, display: &str) -> (Kill, (x11rb::rust_connection::RustConnection, usize)) {
    let x = Kill(
        Command::new(xvfb)
            // -br: a black root window, not the default weave, so only our window can pass.
            .args([display, "-screen", "0", "800x600x24", "-nolisten", "tcp", "-br"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let start = Instant::now();
    loop {
        match x11rb::connect(Some(display)) {
            Ok(c) => return (x, c),
            Err(e) if start.elapsed() > Duration::from_secs(15) => panic!("timed out: Xvfb did not come up: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
}

#[test]
fn the_window_shows_the_volume_under_xvfb_cpu_reprojection() {
    window_shows_the_volume("cpu", 0);
}

#[test]
fn the_window_shows_the_volume_under_xvfb_gpu_reprojection() {
    window_shows_the_volume("gpu", 100);
}

fn window_shows_the_volume(on: &str, display_offset: u32) {
    let Some(xvfb) = xvfb_binary() else {
        assert!(!ci(), "CI=true but Xvfb is missing: scripts/test.sh installs xvfb");
        eprintln!("SKIP: Xvfb not installed (apt-get install xvfb mesa-vulkan-drivers)");
        return;
    };
    let display = format!(":{}", 90 + display_offset + std::process::id() % 100);
    let runtime = std::env::temp_dir().join(format!("voxwarp-xdg-{}-{on}", std::process::id()));
    std::fs::create_dir_all(&runtime).unwrap();
    let (_x, (conn, screen)) = xvfb_on(xvfb, &display);
    let root = conn.setup().roots[screen].root;
    let log = runtime.join("demo.log");
    let demo = Kill(
        Command::new(env!("CARGO_BIN_EXE_voxwarp"))
            .args(["demo", "--mode", "desktop", "--volume", "builtin:sphere:48", "--tf", "iso", "--size", "640x480"])
            .args(["--latency", "50", "--window-seconds", "60", "--reproject-on", on])
            .arg("--out")
            .arg(runtime.join("out"))
            .env("RUST_LOG", "info")
            .env("DISPLAY", &display)
            .env("XDG_RUNTIME_DIR", &runtime)
            .env_remove("WAYLAND_DISPLAY")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let mut best = (0.0, 0.0);
    let deadline = Instant::now() + Duration::from_secs(90);
    while Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(500));
        let img = conn.get_image(ImageFormat::Z_PIXMAP, root, 0, 0, 800, 600, !0).unwrap().reply().unwrap();
        // The window sits at the origin. The HUD takes a 254-pixel strip at its right edge, and
        // the volume is framed in the 386x480 left of it: the sphere fills that space's middle,
        // the strip below the HUD stays background, and outside the window the root is black.
        let centre = stats(&img.data, 800, 143, 190, 100, 100);
        let corner = stats(&img.data, 800, 560, 400, 60, 60);
        let outside = stats(&img.data, 800, 700, 0, 100, 600);
        best = centre;
        if centre.0 > 80.0 && corner.0 < 20.0 && outside.0 < 5.0 {
            drop(demo);
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            assert!(!text.contains("falling back to headless"), "the demo fell back:\n{text}");
            assert!(text.contains(&format!("reprojecting on the {}", on.to_uppercase())), "{text}");
            return;
        }
    }
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    panic!("the window never showed the volume (centre mean/std {best:?}); demo log:\n{text}");
}

/// Powerwall stereo in the window, reprojected on the GPU through the same per-eye interface
/// as mono: frame-sequential, the eye locked to the vsync counter, both eyes of one instant.
/// Judged from the window's own frame log and summary line.
#[test]
fn the_window_runs_powerwall_stereo_on_the_gpu() {
    let Some(xvfb) = xvfb_binary() else {
        assert!(!ci(), "CI=true but Xvfb is missing: scripts/test.sh installs xvfb");
        eprintln!("SKIP: Xvfb not installed");
        return;
    };
    let display = format!(":{}", 290 + std::process::id() % 100);
    let dir = std::env::temp_dir().join(format!("voxwarp-window-wall-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (_x, _conn) = xvfb_on(xvfb, &display);
    let out = dir.join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["demo", "--mode", "powerwall", "--volume", "builtin:sphere:32", "--tf", "iso", "--size", "320x240"])
        .args(["--latency", "20", "--window-seconds", "9", "--reproject-on", "gpu", "--out", out.to_str().unwrap()])
        .env("RUST_LOG", "info")
        .env("DISPLAY", &display)
        .env("XDG_RUNTIME_DIR", &dir)
        .env_remove("WAYLAND_DISPLAY")
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{stderr}");
    assert!(!stderr.contains("falling back to headless"), "{stderr}");
    assert!(stderr.contains("reprojecting on the GPU"), "{stderr}");
    assert!(stdout.contains("window:") && stdout.contains("0 mismatches"), "{stdout}");
    let text = std::fs::read_to_string(out.join("frames.jsonl")).expect("the window wrote frames.jsonl");
    let log: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let shown: Vec<&serde_json::Value> = log.iter().filter(|v| v["missed"] == false && !v["left"].is_null()).collect();
    assert!(shown.len() >= 20, "{} vsyncs showed a pair", shown.len());
    for v in &shown {
        let even = v["vsync"].as_u64().unwrap() % 2 == 0;
        assert_eq!(v["shown"], if even { "left" } else { "right" }, "{v}");
        assert_eq!(v["left"], v["right"], "{v}");
    }
    let vsyncs: Vec<u64> = log.iter().map(|v| v["vsync"].as_u64().unwrap()).collect();
    assert!(vsyncs.windows(2).all(|w| w[1] == w[0] + 1), "the log has one record per vsync, in order");
    // The window's report is the log's.
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(r["mode"], "window-powerwall");
    assert_eq!(r["reproject_on"], "gpu");
    assert_eq!(r["vsyncs"].as_u64().unwrap() as usize, log.len());
    assert_eq!(r["displayed_frames"].as_u64().unwrap() as usize, shown.len());
    assert_eq!(r["stereo"]["mismatches"], 0);
    assert_eq!(r["stereo"]["eye_order_violations"], 0);
}
