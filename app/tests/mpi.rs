//! Sort-last over real MPI (`--features mpi`): `mpirun --oversubscribe --allow-run-as-root -n N
//! voxwarp render --mpi` against the single node's `voxwarp render --backend reference`, for
//! every depth heuristic at 2, 3, 4 and 8 ranks, from a NRRD file each rank reads its brick of.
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

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-mpi-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn render(dir: &Path, name: &str, mpi: Option<usize>, args: &[&str]) -> (PathBuf, PathBuf) {
    let (color, depth) = (dir.join(format!("{name}.png")), dir.join(format!("{name}-depth.png")));
    let bin = env!("CARGO_BIN_EXE_voxwarp");
    let mut cmd = match mpi {
        Some(n) => {
            let mut c = Command::new("mpirun");
            c.args(["--oversubscribe", "--allow-run-as-root", "-n", &n.to_string(), bin, "render", "--mpi"]);
            c
        }
        None => {
            let mut c = Command::new(bin);
            c.args(["render", "--backend", "reference"]);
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
    let file = dir.join("blobs.nrrd");
    render_backend::io::save_nrrd(&voxwarp_tests::blobs(), &file, render_backend::io::NrrdEncoding::Raw).unwrap();
    let f = file.to_str().unwrap();
    for tf in ["ramp", "iso:0.3"] {
        for h in ["entry", "exit", "midpoint", "peak", "threshold", "gradient", "relative-threshold", "entry-exit-mean"]
        {
            let args = ["--volume", f, "--tf", tf, "--heuristic", h];
            let single = render(&dir, &format!("single-{h}"), None, &args);
            for n in [2, 3, 4, 8] {
                let what = format!("{tf}, {h}, {n} ranks");
                same(&single, &render(&dir, &format!("mpi-{n}-{h}"), Some(n), &args), &what);
            }
        }
    }
    // A builtin is made whole on each rank; its bricks balance the transfer function.
    let args = ["--volume", "builtin:nested-spheres:40", "--tf", "iso:0.3"];
    same(&render(&dir, "single-b", None, &args), &render(&dir, "mpi-b", Some(3), &args), "builtin, 3 ranks");
}

#[test]
fn settings_bricks_cannot_composite_are_refused_by_name() {
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("refused");
    let out = Command::new("mpirun")
        .args(["--oversubscribe", "--allow-run-as-root", "-n", "2", env!("CARGO_BIN_EXE_voxwarp"), "render", "--mpi"])
        .args(["--volume", "builtin:sphere:16", "--preintegrated", "--out"])
        .arg(dir.join("x.png"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not pre-integrated"), "{err}");
}

/// A rank that fails mid-run (its brick runs past the end of a file cut short; the root's
/// brick reads fine and waits for it) ends the job through MPI_Abort with the rank and the
/// cause named, instead of leaving rank 0 waiting.
#[test]
fn a_failing_rank_ends_the_job_with_its_reason() {
    if mpirun().is_none() {
        return;
    }
    let dir = scratch("failing");
    let file = dir.join("short.nrrd");
    render_backend::io::save_nrrd(&voxwarp_tests::blobs(), &file, render_backend::io::NrrdEncoding::Raw).unwrap();
    let b = std::fs::read(&file).unwrap();
    // Five voxels short: only the brick holding the last row's end misses them.
    std::fs::write(&file, &b[..b.len() - 5]).unwrap();
    let child = Command::new("mpirun")
        .args(["--oversubscribe", "--allow-run-as-root", "-n", "2", env!("CARGO_BIN_EXE_voxwarp"), "render", "--mpi"])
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
