//! Sort-last over real MPI (`--features mpi`): `mpirun --oversubscribe --allow-run-as-root -n N
//! voxwarp render --mpi` against the single node's `voxwarp render` on the same backend (the
//! SIMD cpu caster by default, and the reference one), for every depth heuristic at 2, 3, 4
//! and 8 ranks, from a NRRD file each rank reads its brick of.
//!
//! Tolerances are the issue's: color ≥ 50 dB, depth within ±1 on ≥ 99.9 % of the pixels (the
//! depth PNG holds the codes). Measured: bit-identical.
#![cfg(feature = "mpi")]

use image::GenericImageView;
use std::path::{Path, PathBuf};
use std::process::Command;

fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

fn mpirun() -> Option<&'static str> {
    let found = Command::new("mpirun").arg("--version").output().is_ok_and(|o| o.status.success());
    match found {
        true => Some("mpirun"),
        false if ci() => panic!("CI=true but mpirun is missing: scripts/test.sh installs openmpi-bin"),
        false => {
            eprintln!("SKIP: mpirun is missing (apt-get install openmpi-bin libopenmpi-dev)");
            None
        }
    }
}

/// `mpirun … -n N voxwarp ARGS…`.
fn mpirun_voxwarp(n: usize, args: &[&str]) -> Command {
    let mut c = Command::new("mpirun");
    c.args(["--oversubscribe", "--allow-run-as-root", "-n", &n.to_string(), env!("CARGO_BIN_EXE_voxwarp")]).args(args);
    c
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-mpi-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The blobs test volume, and a raw NRRD of it in `dir` (a file every rank reads its brick of).
fn blobs_nrrd(dir: &Path) -> (render_backend::Volume, PathBuf) {
    let (vol, file) = (voxwarp_tests::blobs(), dir.join("blobs.nrrd"));
    render_backend::io::save_nrrd(&vol, &file, render_backend::io::NrrdEncoding::Raw).unwrap();
    (vol, file)
}

fn render(dir: &Path, name: &str, mpi: Option<usize>, args: &[&str]) -> (PathBuf, PathBuf) {
    let (color, depth) = (dir.join(format!("{name}.png")), dir.join(format!("{name}-depth.png")));
    let bin = env!("CARGO_BIN_EXE_voxwarp");
    let mut cmd = match mpi {
        Some(n) => mpirun_voxwarp(n, &["render", "--mpi"]),
        None => {
            let mut c = Command::new(bin);
            c.arg("render");
            c
        }
    };
    let out = cmd
        .args(["--width", "96", "--height", "80", "--yaw", "35", "--pitch", "25"])
        .args(args)
        .arg("--out")
        .arg(&color)
        .arg("--depth-out")
        .arg(&depth)
        .output()
        .unwrap();
    assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
    (color, depth)
}

fn same(a: &(PathBuf, PathBuf), b: &(PathBuf, PathBuf), what: &str) {
    let (ca, cb) = (image::open(&a.0).unwrap().to_rgba8(), image::open(&b.0).unwrap().to_rgba8());
    let db = reprojection::metrics::psnr(ca.as_raw(), cb.as_raw());
    assert!(db >= 50.0, "{what}: color {db:.1} dB");
    let (da, dd) = (image::open(&a.1).unwrap(), image::open(&b.1).unwrap());
    assert_eq!(da.dimensions(), dd.dimensions());
    let (da, dd) = (da.to_luma16(), dd.to_luma16());
    let px = da.as_raw().len();
    // 16-bit depth PNG values; an 8-bit code step is 257 of them.
    let step = if image::open(&a.1).unwrap().color().bits_per_pixel() > 8 { 1 } else { 257 };
    let off = da.as_raw().iter().zip(dd.as_raw()).filter(|(x, y)| x.abs_diff(**y) > step).count();
    assert!(off as f64 <= 0.001 * px as f64, "{what}: {off} of {px} depth values off by more than a code");
}

#[test]
fn mpi_bricks_composite_to_the_single_node_frame() {
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("render");
    let (_, file) = blobs_nrrd(&dir);
    let f = file.to_str().unwrap();
    // Every heuristic under both compositing methods, and the cpu bricks (the default) at
    // every rank count, each count with two heuristics per TF (a Latin square, not the whole
    // product: each mpirun costs half a second, and the in-process tests, sortlast.rs, run
    // every heuristic at every count); the reference bricks at 3 ranks.
    let heuristics =
        ["entry", "exit", "midpoint", "peak", "threshold", "gradient", "relative-threshold", "entry-exit-mean"];
    for (backend, tfs, ranks) in
        [("cpu", &["ramp", "iso:0.3"][..], &[2, 3, 4, 8][..]), ("reference", &["iso:0.3"], &[3])]
    {
        for (t, &tf) in tfs.iter().enumerate() {
            for (k, h) in heuristics.into_iter().enumerate() {
                let args = ["--volume", f, "--tf", tf, "--heuristic", h, "--backend", backend];
                let single = render(&dir, &format!("single-{backend}-{h}"), None, &args);
                // Shifted by the TF, so each TF pairs each count with other heuristics.
                let n = ranks[(k + t) % ranks.len()];
                for how in ["direct-send", "binary-swap"] {
                    let what = format!("{backend}: {tf}, {h}, {n} ranks, {how}");
                    let args = [&args[..], &["--compositing", how]].concat();
                    same(&single, &render(&dir, &format!("mpi-{backend}-{n}-{h}-{how}"), Some(n), &args), &what);
                }
            }
        }
    }
    // A builtin, generated brick alone on each rank.
    let args = ["--volume", "builtin:nested-spheres:40", "--tf", "iso:0.3"];
    let single = render(&dir, "single-b", None, &args);
    same(&single, &render(&dir, "mpi-b", Some(3), &args), "builtin, 3 ranks");
    let swap = [&args[..], &["--compositing", "binary-swap"]].concat();
    same(&single, &render(&dir, "mpi-b-swap", Some(5), &swap), "builtin, 5 ranks, binary swap");
}

/// A file's bricks balance the transfer function's visible cells, though no rank reads the
/// whole file: the ranks build the grid from one slab each, and the tree is the one built in
/// process from the whole volume's grid (and not the one balancing voxels).
#[test]
fn a_files_bricks_balance_the_visible_cells() {
    use render_backend::bricks::{KdTree, Region};
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("balance");
    let (vol, file) = blobs_nrrd(&dir);
    let json = dir.join("stats.json");
    let out = mpirun_voxwarp(3, &["render", "--mpi"])
        .args(["--volume", file.to_str().unwrap(), "--tf", "iso:0.6", "--width", "32", "--height", "24", "--out"])
        .arg(dir.join("x.png"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let bricks: Vec<Region> = serde_json::from_value(stats["mpi"]["bricks"].clone()).unwrap();
    let mut grid = render_backend::grid::MacroGrid::build(&vol);
    let tf = render_backend::TransferFunction::from_spec("iso:0.6").unwrap();
    grid.classify(&render_backend::RenderSettings::default().lut(&tf));
    assert!(grid.empty_fraction() > 0.3, "a scene whose balance by cells differs from by voxels");
    let owned = |t: KdTree| t.bricks.into_iter().map(|b| b.owned).collect::<Vec<_>>();
    let by_cells = owned(KdTree::for_grid(vol.dims, &grid, 3).unwrap());
    let by_voxels =
        owned(KdTree::build(vol.dims, 3, &|r: &Region| r.iter().map(|a| a.len() as u64).product()).unwrap());
    assert_ne!(by_cells, by_voxels);
    assert_eq!(bricks, by_cells);
}

#[test]
fn settings_bricks_cannot_composite_are_refused_by_name() {
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("refused");
    for (flags, why) in [
        (&["--preintegrated"][..], "not pre-integrated"),
        (&["--backend", "gpu"], "--backend cpu or reference, not gpu"),
        (&["--tile", "8x8"], "not to --mpi"),
        (&["--no-skip-tree"], "not to --mpi"),
        (&["--no-cubes"], "not to --mpi"),
    ] {
        let out = mpirun_voxwarp(2, &["render", "--mpi"])
            .args(["--volume", "builtin:sphere:16"])
            .args(flags)
            .arg("--out")
            .arg(dir.join("x.png"))
            .output()
            .unwrap();
        assert!(!out.status.success(), "{flags:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(why), "{flags:?}: {err}");
    }
}

/// A rank that fails mid-run (its slab of the grid runs past the end of a file cut short; the
/// root's reads fine and waits for it) ends the job through MPI_Abort with the rank and the
/// cause named, instead of leaving rank 0 waiting.
#[test]
fn a_failing_rank_ends_the_job_with_its_reason() {
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("failing");
    let (_, file) = blobs_nrrd(&dir);
    let b = std::fs::read(&file).unwrap();
    // Five voxels short: only the slab and the brick holding the last row's end miss them.
    std::fs::write(&file, &b[..b.len() - 5]).unwrap();
    let child = mpirun_voxwarp(2, &["render", "--mpi"])
        .args(["--volume", file.to_str().unwrap(), "--width", "32", "--height", "24", "--out"])
        .arg(dir.join("x.png"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let id = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || tx.send(child.wait_with_output()));
    // Far beyond the half second it takes: only a hang reaches it.
    let Ok(out) = rx.recv_timeout(std::time::Duration::from_secs(60)) else {
        let _ = Command::new("kill").args(["-9", &id.to_string()]).status();
        panic!("the job hung with a failed rank");
    };
    let out = out.unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("rank 1") && err.contains("truncated"), "{err}");
    assert!(!dir.join("x.png").exists(), "rank 0 wrote a frame without rank 1's parts");
}

/// `voxwarp serve --mpi` under mpirun, its address and its ranks' pids from what it prints.
struct Job {
    child: std::process::Child,
    addr: std::net::SocketAddr,
    pids: Vec<u32>,
    _lines: std::thread::JoinHandle<()>,
}

impl Job {
    fn start(ranks: usize, mpirun_args: &[&str], args: &[&str]) -> Job {
        use std::io::BufRead;
        let mut child = Command::new("mpirun")
            .args(["--oversubscribe", "--allow-run-as-root"])
            .args(mpirun_args)
            .args(["-n", &ranks.to_string(), env!("CARGO_BIN_EXE_voxwarp"), "serve", "--mpi"])
            .args(["--bind", "127.0.0.1:0", "--no-announce"])
            .args(args)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let lines = std::thread::spawn(move || {
            for l in std::io::BufReader::new(out).lines().map_while(Result::ok) {
                eprintln!("job: {l}");
                let _ = tx.send(l);
            }
        });
        let (mut addr, mut pids) = (None, vec![0; ranks]);
        let end = std::time::Instant::now() + std::time::Duration::from_secs(120);
        while addr.is_none() || pids.contains(&0) {
            let left = end.saturating_duration_since(std::time::Instant::now());
            let l = rx.recv_timeout(left).expect("serve --mpi did not start");
            if let Some(a) = l.split("listening on ").nth(1) {
                addr = a.split_whitespace().next().and_then(|a| a.parse().ok());
            }
            // "rank R of N (pid P) holds …"
            if let Some((r, rest)) = l.split("rank ").nth(1).and_then(|s| s.split_once(" of ")) {
                let pid = rest.split("(pid ").nth(1).and_then(|p| p.split(')').next()?.parse().ok());
                if let (Ok(r), Some(pid)) = (r.parse::<usize>(), pid) {
                    pids[r] = pid;
                }
            }
        }
        Job { child, addr: addr.unwrap(), pids, _lines: lines }
    }
}

impl Drop for Job {
    fn drop(&mut self) {
        // mpirun passes SIGTERM on to the ranks; SIGKILL only if that did not end it.
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        for _ in 0..100 {
            if self.child.try_wait().ok().flatten().is_some() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// CPU time (user + system) a process has used, in seconds.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command's closing parenthesis: state is field 3, utime 14, stime 15.
    let f: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    let out = Command::new("getconf").arg("CLK_TCK").output().unwrap();
    ticks / String::from_utf8_lossy(&out.stdout).trim().parse::<f64>().unwrap()
}

/// The ranks of an idle `serve --mpi` wait for rank 0 without spinning: Open MPI's blocking
/// receive polls on its core (it only yields when oversubscribed), which took the cores of a
/// display on the same machine. Polled with sleeps, an idle worker used 1.6 % of a core here;
/// a spinning one, alone on a core, would use close to 100 %, and with every core shared by
/// the test's other jobs still well over the bound of 25 %.
#[test]
fn idle_ranks_do_not_spin() {
    if mpirun().is_none() {
        return;
    }
    let job = Job::start(3, &[], &["--volume", "builtin:sphere:32"]);
    let before: Vec<f64> = job.pids[1..].iter().map(|&p| cpu_seconds(p)).collect();
    let t = std::time::Instant::now();
    std::thread::sleep(std::time::Duration::from_secs(3));
    let secs = t.elapsed().as_secs_f64();
    for (&pid, before) in job.pids[1..].iter().zip(before) {
        let used = (cpu_seconds(pid) - before) / secs;
        assert!(used < 0.25, "an idle rank (pid {pid}) used {:.0} % of a core", used * 100.0);
    }
}

fn request(ts: u64, camera: &reprojection::Camera) -> net::wire::RenderRequest {
    let eye = |eye| net::wire::EyeView { eye, view: camera.view, proj: camera.proj, viewport: camera.viewport };
    net::wire::RenderRequest {
        timestamp_ns: ts,
        request: ts,
        eyes: vec![eye(reprojection::Eye::Left), eye(reprojection::Eye::Right)],
        heuristic: reprojection::DepthHeuristic::Entry,
        lighting: reprojection::Lighting::Server,
        acked: Vec::new(),
        step: None,
    }
}

/// Request timestamps: they must grow for the client to take a pair.
static TS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

fn now_ts() -> u64 {
    TS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Waits up to `secs` for `f`, asking for a new pair every 50 ms as a display does.
fn until(client: &net::client::Client, camera: &reprojection::Camera, secs: u64, f: impl Fn() -> bool) -> bool {
    let end = std::time::Instant::now() + std::time::Duration::from_secs(secs);
    while std::time::Instant::now() < end {
        if f() {
            return true;
        }
        let ts = TS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        client.request(request(ts, camera));
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    f()
}

fn last_error(c: &net::client::Client) -> String {
    c.stats().last_error.lock().unwrap().clone().unwrap_or_default()
}

/// Through `serve --mpi` on 3 ranks by direct send and on 4 by binary swap, a client's pair
/// is the single node's frame (the same cpu caster composited from the bricks): color ≥
/// 50 dB and depth codes within one on 99.9 % of the pixels, the bounds (measured:
/// identical). A client's own transfer function is built on every rank, and its frames match
/// too.
#[test]
fn serve_mpi_pairs_are_the_single_node_frames() {
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("serve");
    let (vol, file) = blobs_nrrd(&dir);
    let vol = std::sync::Arc::new(vol);
    // Depth over the content (the default) and over the box, each fitted as the single node's.
    for (ranks, how, range) in [(3, "direct-send", "content"), (4, "binary-swap", "box")] {
        serve_pairs(&vol, &file, ranks, how, range);
    }
}

fn serve_pairs(vol: &std::sync::Arc<render_backend::Volume>, file: &Path, ranks: usize, how: &str, range: &str) {
    use render_backend::{BackendKind, DepthRangeMode, RenderSettings, Renderer, TransferFunction};
    use reprojection::{Camera, DepthHeuristic, FrameSource, Lighting, Viewport};
    let file = file.to_str().unwrap();
    let args = ["--volume", file, "--tf", "ramp", "--shading", "--compositing", how, "--depth-range", range];
    let job = Job::start(ranks, &[], &args);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let _guard = rt.enter();
    let client = net::client::Client::spawn(net::client::ClientConfig::new(job.addr));
    let camera = Camera::orbit(vol.bounding_radius(), 35.0, 25.0, 0.0, 1.0, 45.0, Viewport::new(96, 80));
    let depth_range = if range == "box" { DepthRangeMode::Box } else { DepthRangeMode::Content };
    let settings = RenderSettings { shading: Some(Default::default()), depth_range, ..Default::default() };
    for tf in ["ramp", "iso:0.3"] {
        if tf != "ramp" {
            client.set_transfer_function(tf);
        }
        // A pair asked for well after the switch comes from this transfer function.
        let after = now_ts() + 5;
        let got = until(&client, &camera, 60, || client.slot().latest().is_some_and(|p| p.timestamp_ns > after));
        assert!(got, "{how}, {tf}: no pair through serve --mpi ({})", last_error(&client));
        let pair = client.slot().latest().unwrap();
        let single = Renderer::new(
            vol.clone(),
            &TransferFunction::from_spec(tf).unwrap(),
            settings.clone(),
            BackendKind::Cpu(Default::default()),
        )
        .unwrap()
        .render_frame(&camera, DepthHeuristic::Entry, Lighting::Server)
        .unwrap();
        for f in &pair.eyes {
            assert_eq!((f.width, f.height), (single.width, single.height));
            let db = reprojection::metrics::psnr(&f.color, &single.color);
            assert!(db >= 50.0, "{how}, {tf}: color {db:.1} dB against the single node");
            let px = f.color.len() / 4;
            let off = (0..px).filter(|&i| f.depth.code(i).abs_diff(single.depth.code(i)) > 1).count();
            assert!(off as f64 <= 0.001 * px as f64, "{how}, {tf}: {off} depth codes off by more than one");
        }
        assert!(pair.eyes[0].depth_coverage() > 0.05, "{tf}: the blobs should be in view");
    }
}

/// A rank killed mid-session. Under mpirun's defaults the job ends, and rank 0 tells its
/// client why before it goes. Under `mpirun --enable-recovery` rank 0 stays up: the frame
/// waiting on the dead rank fails after `--rank-timeout`, the client is told which rank fell
/// silent, and a new client is refused with the same reason. The display keeps its last pair,
/// and nothing hangs, by direct send and by binary swap.
#[test]
fn a_lost_rank_is_reported_to_the_client() {
    if mpirun().is_none() {
        return;
    }
    use reprojection::{Camera, Viewport};
    let dir = scratch("lost");
    let (vol, file) = blobs_nrrd(&dir);
    let camera = Camera::orbit(vol.bounding_radius(), 35.0, 25.0, 0.0, 1.0, 45.0, Viewport::new(64, 48));
    let rt = tokio::runtime::Runtime::new().unwrap();
    let _guard = rt.enter();
    let silent = "rank 1 took nothing and sent nothing for";
    for (mpirun_args, says, how) in [
        (&[][..], "the MPI job is ending", "direct-send"),
        (&["--enable-recovery"][..], silent, "direct-send"),
        // Over two ranks rank 1 is rank 0's only partner, so binary swap names it too.
        (&["--enable-recovery"][..], silent, "binary-swap"),
    ] {
        let args = ["--volume", file.to_str().unwrap(), "--rank-timeout", "2", "--compositing", how];
        let job = Job::start(2, mpirun_args, &args);
        let client = net::client::Client::spawn(net::client::ClientConfig::new(job.addr));
        assert!(until(&client, &camera, 60, || client.slot().latest().is_some()), "no first pair");
        let _ = Command::new("kill").args(["-9", &job.pids[1].to_string()]).status();
        let told = until(&client, &camera, 30, || last_error(&client).contains(says));
        assert!(told, "{mpirun_args:?} {how}: the client was not told '{says}': '{}'", last_error(&client));
        assert!(client.slot().latest().is_some(), "the last pair stays on screen");
        if !mpirun_args.is_empty() {
            let late = net::client::Client::spawn(net::client::ClientConfig::new(job.addr));
            let refused = until(&late, &camera, 20, || last_error(&late).contains("rank 1"));
            assert!(refused, "{how}: a new client was not told of the lost rank: '{}'", last_error(&late));
            assert!(late.slot().latest().is_none());
        }
    }
}

/// `bench composite` on 2 ranks, both methods: a table on stdout, and runs with the interface's
/// keys. Records travel sparse (a 2-bit state a pixel, then 25 floats for each part that holds
/// something). Under direct send rank 1 sends its parts and its answers to asks, at most one per
/// pixel in each of two rounds: between the states alone and three times the dense parts, and
/// fewer than the dense parts, since its brick covers part of the view.
#[test]
fn bench_composite_reports_per_rank_figures() {
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("bench");
    let json = dir.join("composite.json");
    let out = mpirun_voxwarp(2, &["bench", "composite"])
        .args(["--volume", "builtin:nested-spheres:40", "--sizes", "64x48,96x80", "--frames", "2", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        table.contains("| ranks | method | size | render ms | composite ms | frame ms |")
            && table.contains("| 2 | direct-send | 96x80 |")
            && table.contains("| 2 | binary-swap | 96x80 |"),
        "{table}"
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let runs = r["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4);
    let cases = [(64, 48, "direct-send"), (64, 48, "binary-swap"), (96, 80, "direct-send"), (96, 80, "binary-swap")];
    for (run, (w, h, method)) in runs.iter().zip(cases) {
        assert_eq!((run["ranks"].as_u64(), run["method"].as_str()), (Some(2), Some(method)), "{run}");
        assert_eq!((run["width"].as_u64(), run["height"].as_u64()), (Some(w), Some(h)), "{run}");
        let ms = |k: &str| run[k].as_f64().unwrap();
        assert!(ms("render_ms") > 0.0 && ms("composite_ms") > 0.0, "{run}");
        // Rank 0's frame holds its composite. (Against the slowest rank's render time it is
        // off by the ranks' skew at the barrier, 2.6 ms on a loaded CI run: not asserted.)
        assert!(ms("frame_ms") >= ms("composite_ms"), "{run}");
        let sent = run["bytes_sent_per_rank"].as_f64().unwrap();
        // Binary swap over 2 ranks, the mean of both, all sparse: each sends half its pieces
        // (up to 21 floats a pixel), the front one the chain (up to 1 float a pixel), and rank
        // 1 its finished half (up to 10 floats a pixel).
        let states = 1.0 / 16.0;
        let (lo, hi) = match method {
            "direct-send" => (states, states + 3.0 * 25.0),
            _ => (states / 2.0, (states + 1.0) + (states + 21.0) / 2.0 + (states + 10.0) / 2.0),
        };
        let px = (w * h * 4) as f64;
        assert!(sent >= lo * px && sent <= hi * px, "{method}: {sent} bytes against {lo}..{hi} floats a pixel: {run}");
        if method == "direct-send" {
            assert!(sent < 25.0 * px, "sparse parts of a brick that covers part of the view: {run}");
        }
        let peaks = run["peak_rss_bytes_by_rank"].as_array().unwrap();
        assert_eq!(peaks.len(), 2);
        assert!(peaks.iter().all(|p| p.as_u64().unwrap() > 1 << 20), "{run}");
    }
}

/// Peak resident bytes of every rank of `bench composite` on `n` ranks over `volume`.
fn peak_rss_by_rank(dir: &Path, n: usize, volume: &str) -> Vec<u64> {
    let json = dir.join(format!("peak-{n}.json"));
    let out = Command::new("mpirun")
        .args(["--oversubscribe", "--allow-run-as-root", "-n", &n.to_string(), env!("CARGO_BIN_EXE_voxwarp")])
        .args(["bench", "composite", "--volume", volume, "--sizes", "64x48", "--frames", "1", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{volume}: {}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    r["runs"][0]["peak_rss_bytes_by_rank"].as_array().unwrap().iter().map(|p| p.as_u64().unwrap()).collect()
}

/// A builtin too large to make whole on every rank (640³ u8, 262 MB) is generated brick by
/// brick: the frame is still the single node's, and no rank's peak memory exceeds the issue's
/// bound, 1.1 × (voxel bytes / N) + a rank's fixed overhead. The overhead is measured, as the
/// largest peak of the same job over a 16³ volume.
#[test]
fn a_large_builtin_is_generated_brick_by_brick() {
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("large");
    let args = ["--volume", "builtin:sphere:640", "--tf", "iso:0.5"];
    same(&render(&dir, "single-l", None, &args), &render(&dir, "mpi-l", Some(4), &args), "640³ builtin, 4 ranks");
    let overhead = *peak_rss_by_rank(&dir, 4, "builtin:sphere:16").iter().max().unwrap();
    let voxels = 640u64.pow(3);
    for (rank, peak) in peak_rss_by_rank(&dir, 4, "builtin:sphere:640").into_iter().enumerate() {
        let bound = 1.1 * voxels as f64 / 4.0 + overhead as f64;
        assert!(
            (peak as f64) <= bound,
            "rank {rank}: peak {:.0} MB over the bound {:.0} MB (overhead {:.0} MB)",
            peak as f64 / 1e6,
            bound / 1e6,
            overhead as f64 / 1e6
        );
    }
}
