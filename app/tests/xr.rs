//! The real OpenXR path end to end: the Khronos loader (libopenxr-loader1) loads the scripted
//! test runtime (tests/xr-runtime, a cdylib) through XR_RUNTIME_JSON, and `voxwarp demo --mode
//! openxr` runs a session of N frames on lavapipe. The runtime checks every submitted layer
//! against its scripted head and reads the submitted images back; its report is asserted here.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-xr-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The test runtime next to the binary (scripts/test.sh builds it first), or `None` with a reason.
fn runtime() -> Option<PathBuf> {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_voxwarp"));
    let so = bin.parent().unwrap().join("libvoxwarp_xr_test_runtime.so");
    let loader = Path::new("/usr/lib/x86_64-linux-gnu/libopenxr_loader.so.1");
    let missing = if !so.exists() {
        Some(format!("{} (cargo build --release -p voxwarp-xr-test-runtime)", so.display()))
    } else if !loader.exists() {
        Some(format!("{} (apt-get install libopenxr-loader1)", loader.display()))
    } else {
        None
    };
    match missing {
        None => Some(so),
        Some(m) if ci() => panic!("CI=true but {m} is missing: scripts/test.sh installs and builds it"),
        Some(m) => {
            eprintln!("SKIP: {m} is missing");
            None
        }
    }
}

fn manifest(dir: &Path, so: &Path) -> PathBuf {
    let p = dir.join("runtime.json");
    let json = serde_json::json!({
        "file_format_version": "1.0.0",
        "runtime": {"name": "voxwarp scripted test runtime", "library_path": so},
    });
    std::fs::write(&p, serde_json::to_vec(&json).unwrap()).unwrap();
    p
}

/// Once the first stereo pair has arrived, every submitted frame shows the volume in both eyes,
/// the left eye's copy further right (the volume is in front of the viewer). Before it, the
/// eyes show the background: the session does not wait for the network.
fn shows_the_volume(r: &serde_json::Value) {
    let cov = r["coverage"].as_array().unwrap();
    let cx = r["centroid_x"].as_array().unwrap();
    let at = |i: usize, e: usize| (cov[i][e].as_f64().unwrap(), cx[i][e].as_f64().unwrap());
    let first =
        (0..cov.len()).find(|&i| at(i, 0).0 > 0.0 || at(i, 1).0 > 0.0).expect("no frame ever showed the volume");
    assert!(cov.len() - first >= 10, "the first pair came at frame {first} of {}", cov.len());
    for i in first..cov.len() {
        let ((l, xl), (rr, xr)) = (at(i, 0), at(i, 1));
        assert!(l > 0.05 && rr > 0.05, "frame {i}: coverage {l:.3} / {rr:.3}");
        assert!(xl > xr, "frame {i}: left centroid {xl:.1} not right of the right one {xr:.1}");
    }
}

fn demo(dir: &Path, so: &Path, env: &[(&str, &str)], extra: &[&str]) -> (Output, Option<serde_json::Value>) {
    let report = dir.join("runtime-report.json");
    let _ = std::fs::remove_file(&report);
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_voxwarp"));
    cmd.args(["demo", "--mode", "openxr", "--volume", "builtin:marschner-lobb:48", "--tf", "ramp", "--latency", "20"])
        .args(["--out", dir.join("out").to_str().unwrap()])
        .args(extra)
        .env("XR_RUNTIME_JSON", manifest(dir, so))
        .env("VOXWARP_XR_REPORT", &report)
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = output_or_hang(&mut cmd, HANG_GUARD);
    let r = std::fs::read(&report).ok().map(|b| serde_json::from_slice(&b).unwrap());
    (out, r)
}

/// Far beyond any session here (a few seconds, 5 s more without EXITING): only a hang reaches it.
const HANG_GUARD: std::time::Duration = std::time::Duration::from_secs(120);

/// Runs `cmd` to its end; a run still going after `guard` is killed and the test panics as hung.
fn output_or_hang(cmd: &mut Command, guard: std::time::Duration) -> Output {
    use std::process::Stdio;
    let child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("voxwarp runs");
    let id = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(guard) {
        Ok(out) => out.expect("voxwarp runs"),
        Err(_) => {
            let _ = Command::new("kill").args(["-9", &id.to_string()]).status();
            panic!("timed out: voxwarp did not end within {guard:?} (hung)");
        }
    }
}

#[test]
fn openxr_session_submits_the_volume_at_the_scripted_poses() {
    let Some(so) = runtime() else { return };
    let dir = scratch("session");
    // Enough frames that the first pair arrives well before the end, also on a loaded machine.
    let frames = 180;
    let (out, report) = demo(&dir, &so, &[], &["--no-fallback", "--xr-frames", &frames.to_string()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let r = report.expect("the runtime wrote its report");
    assert_eq!(r["errors"].as_array().unwrap().len(), 0, "runtime saw errors: {}", r["errors"]);
    // The session ran through the whole lifecycle and ended on request.
    let states: Vec<&str> = r["states"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    for s in ["READY", "SYNCHRONIZED", "VISIBLE", "FOCUSED", "STOPPING", "EXITING"] {
        assert!(states.contains(&s), "state {s} never reached: {states:?}");
    }
    let ended = r["frames_ended"].as_u64().unwrap();
    assert!(ended >= frames as u64, "{ended} frames ended");
    assert_eq!(r["layers"].as_u64().unwrap(), ended, "one projection layer per frame");
    assert_eq!(r["views_checked"].as_u64().unwrap(), 2 * ended);
    // Poses and fovs are the scripted ones at each frame's predicted display time: passed
    // through, so only f32 rounding may differ.
    assert!(r["max_position_error_m"].as_f64().unwrap() < 1e-6, "{}", r["max_position_error_m"]);
    assert!(r["max_orientation_error"].as_f64().unwrap() < 1e-6, "{}", r["max_orientation_error"]);
    assert!(r["max_fov_error_rad"].as_f64().unwrap() < 1e-6, "{}", r["max_fov_error_rad"]);
    // Depth went with every view (the runtime offers XR_KHR_composition_layer_depth).
    assert_eq!(r["depth_infos"].as_u64().unwrap(), 2 * ended);
    shows_the_volume(&r);
    let ours: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("out/report.json")).unwrap()).unwrap();
    assert_eq!(ours["mode"], "openxr");
    assert!(ours["frames_with_pair"].as_u64().unwrap() > 0);
    // No controller connected: bindings were offered, nothing was done with them.
    assert!(ours["controller_profiles"].as_array().unwrap().len() >= 2, "{}", ours["controller_profiles"]);
    assert!(ours["controller"].is_null() && ours["interaction"].is_null(), "{ours}");
    assert!(ours["depth_layer"].as_bool().unwrap());
    // Requests look ahead through the runtime: the views are located at the time their frame
    // will be seen, so the error left is the pose's change within the one vsync of scoring,
    // far below the motion over the horizon.
    let p = &ours["prediction"];
    assert_eq!(p["predict"], "auto");
    assert!(p["scored"].as_u64().unwrap() > 20, "{p}");
    let (err, motion) = (p["error_deg"]["p50"].as_f64().unwrap(), p["unpredicted_deg"]["p50"].as_f64().unwrap());
    assert!(err < 0.3 * motion, "prediction error {err}° against {motion}° of motion: {p}");
}

#[test]
fn a_runtime_refusing_vulkan_falls_back_with_one_line_or_fails_with_no_fallback() {
    let Some(so) = runtime() else { return };
    let dir = scratch("refuse");
    let env = [("VOXWARP_XR_VULKAN", "0")];
    let (out, _) = demo(&dir, &so, &env, &["--no-fallback"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("XR_KHR_vulkan_enable2"), "{stderr}");
    let (out, _) = demo(&dir, &so, &env, &["--seconds", "0.5", "--size", "96x64"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let line: Vec<&str> = stderr.lines().filter(|l| l.contains("OpenXR unavailable")).collect();
    assert_eq!(line.len(), 1, "{stderr}");
    assert!(line[0].contains("falling back to the desktop mode"), "{}", line[0]);
    // Desktop without a display runs headless and writes its report.
    assert!(dir.join("out/report.json").exists());
}

#[test]
fn no_runtime_names_the_cause() {
    let dir = scratch("none");
    let out = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["demo", "--mode", "openxr", "--no-fallback", "--volume", "builtin:sphere:32"])
        .args(["--out", dir.join("out").to_str().unwrap()])
        .env("XR_RUNTIME_JSON", dir.join("no-such-runtime.json"))
        .env_remove("DISPLAY")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    let line = stderr.lines().find(|l| l.contains("OpenXR unavailable")).unwrap_or_else(|| panic!("{stderr}"));
    assert!(
        line.contains("ERROR_RUNTIME_UNAVAILABLE") || line.contains("libopenxr_loader"),
        "the cause is not named: {line}"
    );
}

/// A runtime that loses the session (LOSS_PENDING) ends the loop cleanly: no more frames, the
/// session and instance are destroyed (the runtime's report is written at xrDestroyInstance).
#[test]
fn a_lost_session_ends_cleanly() {
    let Some(so) = runtime() else { return };
    let dir = scratch("loss");
    let (out, report) = demo(&dir, &so, &[("VOXWARP_XR_LOSS_AFTER", "12")], &["--no-fallback"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = report.expect("the runtime wrote its report at xrDestroyInstance");
    let states: Vec<&str> = r["states"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    assert_eq!(states.last(), Some(&"LOSS_PENDING"), "{states:?}");
    let ended = r["frames_ended"].as_u64().unwrap();
    assert!((11..=12).contains(&ended), "{ended} frames ended after a loss at 12");
    assert_eq!(r["errors"].as_array().unwrap().len(), 0, "{}", r["errors"]);
}

/// `view --mode openxr` against a running `serve --backend gpu`: the display client's XR session
/// gets its stereo pairs over real TCP from a GPU-rendering server.
#[test]
fn view_runs_an_openxr_session_against_serve() {
    let Some(so) = runtime() else { return };
    let dir = scratch("view");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let _server = Kill(
        Command::new(env!("CARGO_BIN_EXE_voxwarp"))
            .args([
                "serve",
                "--bind",
                &addr,
                "--backend",
                "gpu",
                "--volume",
                "builtin:marschner-lobb:48",
                "--tf",
                "ramp",
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let start = std::time::Instant::now();
    while std::net::TcpStream::connect(&addr).is_err() {
        if start.elapsed().as_secs() > 30 {
            panic!("timed out: serve did not start listening");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let report = dir.join("runtime-report.json");
    let out = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["view", "--connect", &addr, "--mode", "openxr", "--no-fallback", "--xr-frames", "300", "--tf", "ramp"])
        .args(["--latency", "0", "--out", dir.join("out").to_str().unwrap()])
        .env("XR_RUNTIME_JSON", manifest(&dir, &so))
        .env("VOXWARP_XR_REPORT", &report)
        .env_remove("DISPLAY")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["errors"].as_array().unwrap().len(), 0, "{}", r["errors"]);
    shows_the_volume(&r);
    let ours: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("out/report.json")).unwrap()).unwrap();
    assert!(ours["frames_with_pair"].as_u64().unwrap() > 0, "{ours}");
}

/// Tracking lost for a stretch (views without the valid flags, NaN poses): those frames submit
/// no layer, the rest go on at the scripted poses. A runtime that never sends EXITING after
/// STOPPING: the app leaves on its own after its timeout.
#[test]
fn invalid_views_and_a_runtime_that_never_exits() {
    let Some(so) = runtime() else { return };
    let dir = scratch("invalid");
    let env = [("VOXWARP_XR_INVALID_VIEWS", "20-29"), ("VOXWARP_XR_NO_EXITING", "1")];
    // `demo` panics if the app hangs; that it left on its own timeout is `exit_timed_out` below.
    let (out, report) = demo(&dir, &so, &env, &["--no-fallback", "--xr-frames", "90"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = report.expect("the runtime wrote its report at xrDestroyInstance");
    // Poses checked against the script: none of the NaN ones was submitted.
    assert_eq!(r["errors"].as_array().unwrap().len(), 0, "{}", r["errors"]);
    assert_eq!(r["invalid_views_sent"].as_u64().unwrap(), 10);
    let ended = r["frames_ended"].as_u64().unwrap();
    assert_eq!(r["layers"].as_u64().unwrap(), ended - 10, "frames with invalid views submit no layer");
    let states: Vec<&str> = r["states"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    assert!(!states.contains(&"EXITING"), "{states:?}");
    let ours: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("out/report.json")).unwrap()).unwrap();
    assert_eq!(ours["invalid_views"], 10, "{ours}");
    assert_eq!(ours["exit_timed_out"], true, "{ours}");
    assert_eq!(ours["stereo"]["mismatches"], 0, "{ours}");
    assert!(dir.join("out/frames.jsonl").exists());
}

/// A headset viewer with no server gives up at --connect-timeout, ends its session cleanly and
/// says why, instead of waiting for frames forever.
#[test]
fn openxr_view_without_a_server_gives_up_with_the_reason() {
    let Some(so) = runtime() else { return };
    let dir = scratch("no-server");
    let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().to_string();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_voxwarp"));
    cmd.args(["view", "--connect", &free, "--mode", "openxr", "--no-fallback", "--connect-timeout", "1"])
        .args(["--out", dir.join("out").to_str().unwrap()])
        .env("XR_RUNTIME_JSON", manifest(&dir, &so))
        .env("VOXWARP_XR_REPORT", dir.join("runtime-report.json"))
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY");
    let out = output_or_hang(&mut cmd, HANG_GUARD);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("no frame within") && stderr.contains("connection refused"), "{stderr}");
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("runtime-report.json")).unwrap()).unwrap();
    let states: Vec<&str> = r["states"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    assert!(states.contains(&"EXITING"), "the session did not end cleanly: {states:?}");
}

/// Centroid columns of both eyes at frame `i` of the runtime's report.
fn centroid(r: &serde_json::Value, i: usize) -> [f64; 2] {
    let c = &r["centroid_x"][i];
    [c[0].as_f64().unwrap(), c[1].as_f64().unwrap()]
}

/// Scripted Touch controllers, a still head (tests/xr-runtime/src/input.rs has the script): the
/// right hand grabs, steps 6 cm to the right, turns 40° and lets go; the trigger, both hands
/// spreading and the thumbstick follow. Checked in what the runtime was given and in what the
/// display logged.
#[test]
fn openxr_controllers_grab_turn_scale_and_cycle() {
    let Some(so) = runtime() else { return };
    let dir = scratch("hands");
    let env = [("VOXWARP_XR_HANDS", "touch"), ("VOXWARP_XR_HEAD", "still")];
    // 700 frames last at least 7.7 s at 90 Hz; the script ends at 5.8 s.
    let (out, report) = demo(&dir, &so, &env, &["--no-fallback", "--xr-frames", "700"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = report.expect("the runtime wrote its report");
    assert_eq!(r["errors"].as_array().unwrap().len(), 0, "runtime saw errors: {}", r["errors"]);
    assert_eq!(r["controller_profile"], "/interaction_profiles/oculus/touch_controller");
    assert!(r["actions_synced"].as_u64().unwrap() >= r["frames_ended"].as_u64().unwrap());
    let ours: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("out/report.json")).unwrap()).unwrap();
    assert_eq!(ours["controller"], "/interaction_profiles/oculus/touch_controller");
    let i = &ours["interaction"];
    assert_eq!(i["grabs"], 1, "{i}");
    assert!((i["turn_deg"].as_f64().unwrap() - 40.0).abs() < 0.01, "{i}");
    // The hands' span went 0.30 → 0.40 m (f32 poses).
    assert!((i["scale"].as_f64().unwrap() - 4.0 / 3.0).abs() < 1e-4, "{i}");
    assert_eq!((&i["tf_changes"], &i["iso_changes"], &i["steps"]), (&1.into(), &1.into(), &1.into()), "{i}");

    // The step at 1.0 s shows in the first frame displayed at or after it: reprojection moves
    // the volume before the server has a frame of it. Before, the held volume does not move.
    let t: Vec<f64> = r["frame_time_s"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let k = t.iter().position(|&s| s >= 1.0).expect("frames past 1 s");
    let (before, after) = (centroid(&r, k - 1), centroid(&r, k));
    // Held still, the centroid moves only when a new server frame replaces the shown one: under
    // load, rate control renders at half scale, whose silhouette sits within half of one of its
    // pixels, 1 target px (a CI run saw 0.50 px). The step below moves it 7.6 px.
    let steady = (0..k).filter(|&j| t[j] >= 0.6).map(|j| centroid(&r, j));
    for c in steady {
        assert!((c[0] - before[0]).abs() < 1.0 && (c[1] - before[1]).abs() < 1.0, "{c:?} vs {before:?}");
    }
    // 6 cm at 0.55 m is 6.2°: measured 7.6 px right in both eyes of a 160 px, 92° image.
    for e in 0..2 {
        assert!(after[e] - before[e] > 4.0, "eye {e}: the step moved the volume {:.1} px", after[e] - before[e]);
    }

    // The server's frames follow the grab: during the turn the shown frame lags the volume's
    // pose (the warp covers it), and once the hand rests the warp left is nil, so the requests
    // carried the turned model-view. A display whose requests ignored the grab would warp
    // the full 40° from then on.
    let log: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("out/frames.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let warp = |a: f64, b: f64| -> Vec<f64> {
        log.iter()
            .filter(|v| (a..b).contains(&(v["t_ms"].as_f64().unwrap() * 1e-3)))
            .filter_map(|v| v["warp_deg"].as_f64())
            .collect()
    };
    // The hand turns 66.7°/s; the frames shown are at least the simulated 20 ms old: ≥ 1.3°.
    let turning = warp(1.2, 1.8);
    assert!(turning.iter().cloned().fold(0.0, f64::max) > 1.0, "warp during the turn: {turning:?}");
    let rested = warp(2.4, 2.9);
    assert!(!rested.is_empty() && rested.iter().all(|&w| w < 0.5), "warp after the turn: {rested:?}");
    // Within one round trip of the turn's end (the age of the frame that shows it, plus up to
    // four vsyncs for the request to go out and the frame to be matched), the frame shown is
    // rendered at the turned pose. Measured: 50 ms after, the frame 45 ms old.
    let follow = log
        .iter()
        .filter(|v| v["t_ms"].as_f64().unwrap() >= 1800.0)
        .find(|v| v["warp_deg"].as_f64().is_some_and(|w| w < 0.05))
        .expect("a frame at the turned pose");
    let (at, age) = (follow["t_ms"].as_f64().unwrap(), follow["age_ms"][0].as_f64().unwrap());
    assert!(
        at - 1800.0 <= age + 4.0 * 11.2,
        "followed {:.0} ms after the turn, its frame {age:.0} ms old",
        at - 1800.0
    );
    // The volume stays in view, turned and moved.
    let last = r["coverage"].as_array().unwrap().len() - 1;
    assert!(r["coverage"][last][0].as_f64().unwrap() > 0.05);
    assert!((centroid(&r, last)[0] - before[0]).abs() > 4.0);
}

/// The Khronos simple controller has no squeeze or stick: select grabs, menu cycles.
#[test]
fn openxr_simple_controller_grabs_with_select_and_cycles_with_menu() {
    let Some(so) = runtime() else { return };
    let dir = scratch("simple");
    let env = [("VOXWARP_XR_HANDS", "simple"), ("VOXWARP_XR_HEAD", "still")];
    // At least 5.5 s: the grab and the menu click end by 2.8 s, both hands by 4.2 s.
    let (out, report) = demo(&dir, &so, &env, &["--no-fallback", "--xr-frames", "500"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = report.expect("the runtime wrote its report");
    assert_eq!(r["errors"].as_array().unwrap().len(), 0, "runtime saw errors: {}", r["errors"]);
    assert_eq!(r["controller_profile"], "/interaction_profiles/khr/simple_controller");
    let ours: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("out/report.json")).unwrap()).unwrap();
    let i = &ours["interaction"];
    assert_eq!(i["grabs"], 1, "{i}");
    assert!((i["turn_deg"].as_f64().unwrap() - 40.0).abs() < 0.01, "{i}");
    assert_eq!((&i["tf_changes"], &i["iso_changes"]), (&1.into(), &0.into()), "{i}");
}
