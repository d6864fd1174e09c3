//! Time-varying volumes: 4D NRRD and NIfTI, plain and gzip, and numbered raw series read step
//! by step with the voxels written; the series renderer renders the step asked for, exactly as
//! that step's volume alone, keeps a bounded window and prefetches the next steps.

use render_backend::io::{self, LoadOptions, TimeSeries};
use render_backend::series::{SeriesRenderer, AHEAD, WINDOW};
use render_backend::{BackendKind, Renderer, TransferFunction, Volume, VolumeError, VoxelData};
use reprojection::{Camera, DepthHeuristic, FrameSource, Lighting, Viewport};
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use voxwarp_tests::scratch_dir;

const N: usize = 12;

/// Step k: a ball of radius 2 + k/2 voxels (value 40 + 20k inside), u16.
fn steps(count: usize) -> Vec<Volume> {
    (0..count)
        .map(|k| {
            let r = 2.0 + k as f64 / 2.0;
            let data = (0..N * N * N)
                .map(|i| {
                    let (x, y, z) = ((i % N) as f64 - 5.5, ((i / N) % N) as f64 - 5.5, (i / (N * N)) as f64 - 5.5);
                    if (x * x + y * y + z * z).sqrt() < r {
                        40 + 20 * k as u16
                    } else {
                        0
                    }
                })
                .collect();
            Volume::new("t", format!("ball{k}"), [N; 3], [1.0, 1.0, 2.0], VoxelData::U16(data)).unwrap()
        })
        .collect()
}

fn opts() -> LoadOptions {
    LoadOptions::default()
}

fn assert_steps(s: &TimeSeries, want: &[Volume], what: &str) {
    assert_eq!(s.steps, want.len(), "{what}: step count");
    assert_eq!(s.dims, [N; 3], "{what}");
    assert_eq!(s.spacing, [1.0, 1.0, 2.0], "{what}");
    for (k, w) in want.iter().enumerate().rev() {
        let v = s.load_step(k).unwrap_or_else(|e| panic!("{what} step {k}: {e}"));
        match (&v.data, &w.data) {
            (VoxelData::U16(a), VoxelData::U16(b)) => assert!(a == b, "{what}: step {k} differs"),
            _ => panic!("{what}: u16 expected"),
        }
    }
    let e = s.load_step(want.len()).unwrap_err().to_string();
    assert!(e.contains(&format!("time step {} of a series of {}", want.len(), want.len())), "{e}");
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

/// A 4D NIfTI-1: the 3D writer's header with dim[0] = 4 and dim[4] = steps, then every step.
fn nifti_4d(vols: &[Volume], path: &Path) {
    io::save_nifti(&vols[0], path).unwrap();
    let mut b = std::fs::read(path).unwrap();
    b[40..42].copy_from_slice(&4i16.to_le_bytes());
    b[48..50].copy_from_slice(&(vols.len() as i16).to_le_bytes());
    for v in &vols[1..] {
        let VoxelData::U16(d) = &v.data else { unreachable!() };
        b.extend(d.iter().flat_map(|x| x.to_le_bytes()));
    }
    std::fs::write(path, b).unwrap();
}

#[test]
fn four_d_files_and_numbered_series_read_each_step_alone() {
    let dir = scratch_dir("series-formats");
    let want = steps(5);
    // 4D NRRD, attached raw and gzip (the writer's raw payload, gzipped after the header).
    let nrrd = dir.join("ball.nrrd");
    io::save_nrrd_series(&want, &nrrd).unwrap();
    assert_steps(&TimeSeries::open(&nrrd, &opts()).unwrap().expect("4D"), &want, "nrrd");
    let raw = std::fs::read(&nrrd).unwrap();
    let end = raw.windows(2).position(|w| w == b"\n\n").unwrap() + 2;
    let head = String::from_utf8(raw[..end].to_vec()).unwrap().replace("encoding: raw", "encoding: gzip");
    let mut gz = head.into_bytes();
    gz.extend(gzip(&raw[end..]));
    std::fs::write(dir.join("ball_gz.nrrd"), gz).unwrap();
    assert_steps(&TimeSeries::open(&dir.join("ball_gz.nrrd"), &opts()).unwrap().expect("4D"), &want, "nrrd gzip");
    // 4D NIfTI, plain and gzip.
    let nii = dir.join("ball.nii");
    nifti_4d(&want, &nii);
    assert_steps(&TimeSeries::open(&nii, &opts()).unwrap().expect("4D"), &want, "nifti");
    std::fs::write(dir.join("ball2.nii.gz"), gzip(&std::fs::read(&nii).unwrap())).unwrap();
    assert_steps(&TimeSeries::open(&dir.join("ball2.nii.gz"), &opts()).unwrap().expect("4D"), &want, "nifti gzip");
    // A numbered raw series from 1, with one sidecar.
    for (k, v) in want.iter().enumerate() {
        io::save_raw(v, &dir.join(format!("run_{:04}.raw", k + 1))).unwrap();
    }
    std::fs::rename(dir.join("run_0001.json"), dir.join("run.json")).unwrap();
    for k in 2..=want.len() {
        std::fs::remove_file(dir.join(format!("run_{k:04}.json"))).unwrap();
    }
    let pattern = dir.join("run_%04d.raw");
    assert_steps(&TimeSeries::open(&pattern, &opts()).unwrap().expect("numbered"), &want, "raw series");
    // As one volume (render, bench): the first step.
    let first = io::load(pattern.to_str().unwrap(), &opts()).unwrap();
    assert_eq!(first.data.len(), N * N * N);
    assert!(matches!((&first.data, &want[0].data), (VoxelData::U16(a), VoxelData::U16(b)) if a == b));
    // A 3D file is not a series.
    io::save_nrrd(&want[0], &dir.join("one.nrrd"), io::NrrdEncoding::Raw).unwrap();
    assert!(TimeSeries::open(&dir.join("one.nrrd"), &opts()).unwrap().is_none());
}

#[test]
fn bad_series_are_refused_with_the_file_named() {
    let dir = scratch_dir("series-bad");
    let want = steps(3);
    // A 4D NRRD one step short.
    let nrrd = dir.join("short.nrrd");
    io::save_nrrd_series(&want, &nrrd).unwrap();
    let b = std::fs::read(&nrrd).unwrap();
    std::fs::write(&nrrd, &b[..b.len() - N * N * N * 2]).unwrap();
    let e = TimeSeries::open(&nrrd, &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::SizeMismatch { .. }), "{e}");
    // A numbered series with one file of the wrong size.
    for (k, v) in want.iter().enumerate() {
        io::save_raw(v, &dir.join(format!("s_{k}.raw"))).unwrap();
    }
    std::fs::rename(dir.join("s_0.json"), dir.join("s.json")).unwrap();
    std::fs::write(dir.join("s_2.raw"), [0u8; 10]).unwrap();
    let e = TimeSeries::open(&dir.join("s_%d.raw"), &opts()).unwrap_err().to_string();
    assert!(e.contains("s_2.raw"), "{e}");
    // No sidecar.
    std::fs::remove_file(dir.join("s.json")).unwrap();
    let e = TimeSeries::open(&dir.join("s_%d.raw"), &opts()).unwrap_err().to_string();
    assert!(e.contains("s.json"), "{e}");
    // No file at all.
    let e = TimeSeries::open(&dir.join("none_%03d.raw"), &opts()).unwrap_err().to_string();
    assert!(e.contains("none_000.raw"), "{e}");
    // A step over the memory cap is refused before it is read.
    let e = TimeSeries::open(&dir.join("short.nrrd"), &LoadOptions { max_bytes: 100, confine: None }).unwrap_err();
    assert!(matches!(e, VolumeError::TooLarge { .. }), "{e}");
}

fn cam() -> Camera {
    Camera::orbit(0.9, 25.0, 15.0, 0.0, 1.2, 40.0, Viewport::new(48, 40))
}

/// Waits (polling, a bounded number of times) until `cond` holds.
fn eventually(mut cond: impl FnMut() -> bool) -> bool {
    (0..400).any(|_| {
        let ok = cond();
        if !ok {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        ok
    })
}

#[test]
fn the_series_renderer_renders_the_step_asked_for_and_prefetches_the_next() {
    let dir = scratch_dir("series-render");
    let want = steps(9);
    let path = dir.join("ball.nrrd");
    io::save_nrrd_series(&want, &path).unwrap();
    let tf = TransferFunction::from_spec("iso:0.3").unwrap();
    let series = TimeSeries::open(&path, &opts()).unwrap().unwrap();
    let r = SeriesRenderer::new(series, &tf, Default::default(), BackendKind::Reference).unwrap();
    assert_eq!(FrameSource::steps(&r), 9);
    let (h, l) = (DepthHeuristic::RelativeThreshold, Lighting::Server);
    // Every step shares step 0's value range, so a value looks the same at every step.
    let range = want[0].value_range;
    for k in [0u32, 4, 7, 3] {
        let got = r.render_step(k, &cam(), h, l).unwrap();
        let mut v = want[k as usize].clone();
        v.set_value_range(range);
        let alone = Renderer::new(Arc::new(v), &tf, Default::default(), BackendKind::Reference).unwrap();
        let expect = alone.render_frame(&cam(), h, l).unwrap();
        assert!(got.color == expect.color && got.depth == expect.depth, "step {k} is not that step's render");
    }
    // Larger balls cover more: the steps differ, so the check above can fail.
    let cover = |k| r.render_step(k, &cam(), h, l).unwrap().color.chunks(4).filter(|p| p[3] > 0).count();
    assert!(cover(1) < cover(8), "{} vs {}", cover(1), cover(8));
    // After step 8, steps 0 and 1 (wrapping) are prefetched; the window stays bounded.
    assert!(
        eventually(|| {
            let b = r.built_steps();
            (1..=AHEAD as u32).all(|a| b.contains(&((8 + a) % 9)))
        }),
        "prefetched: {:?}",
        r.built_steps()
    );
    assert!(r.built_steps().len() <= WINDOW, "{:?}", r.built_steps());
    assert!(r.switch_ms().iter().all(|ms| ms.is_finite() && *ms >= 0.0));
    // A step past the end wraps; the static renderer has one step.
    assert_eq!(r.render_step(9 + 4, &cam(), h, l).unwrap().color, r.render_step(4, &cam(), h, l).unwrap().color);
}

/// With the SIMD backend, each step's empty-space grid is seeded from the step before and
/// computed again only where the voxels changed (a growing ball changes near its surface):
/// the images are those of a renderer built from scratch for that step.
#[test]
fn each_steps_grid_is_rebuilt_only_where_the_data_changed() {
    use render_backend::cpu::CpuConfig;
    let dir = scratch_dir("series-grid");
    // 40³ so the grid has 125 cells; steps 0..6 grow the ball from radius 6 to 11.
    let n = 40;
    let vols: Vec<Volume> = (0..6)
        .map(|k| {
            let r = 6.0 + k as f64;
            let data = (0..n * n * n)
                .map(|i| {
                    let p = [i % n, (i / n) % n, i / (n * n)].map(|c| c as f64 - 19.5);
                    if (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() < r {
                        200
                    } else {
                        0
                    }
                })
                .collect();
            Volume::new("t", format!("b{k}"), [n; 3], [1.0; 3], VoxelData::U16(data)).unwrap()
        })
        .collect();
    let path = dir.join("grow.nrrd");
    io::save_nrrd_series(&vols, &path).unwrap();
    let tf = TransferFunction::from_spec("iso:0.3").unwrap();
    let kind = BackendKind::Cpu(CpuConfig::default());
    let series = TimeSeries::open(&path, &opts()).unwrap().unwrap();
    let r = SeriesRenderer::new(series, &tf, Default::default(), kind.clone()).unwrap();
    let (h, l) = (DepthHeuristic::RelativeThreshold, Lighting::Server);
    for k in 0..6u32 {
        // Step by step, waiting for each, so the step before is built when a step is.
        let got = r.render_step(k, &cam(), h, l).unwrap();
        let mut v = vols[k as usize].clone();
        v.set_value_range(vols[0].value_range);
        let alone = Renderer::new(Arc::new(v), &tf, Default::default(), kind.clone()).unwrap();
        let want = alone.render_frame(&cam(), h, l).unwrap();
        assert!(got.color == want.color && got.depth == want.depth, "step {k}");
    }
    let cells = r.grid_cells();
    assert_eq!(cells[0].1, cells[0].2, "step 0 computes every cell: {cells:?}");
    // A step seeded from the one before computes only the cells the shell between radii r
    // and r + 1 touches: measured 27–36 of 125. A step whose prefetch started before the
    // step before was built computes all 125.
    let seeded: Vec<_> = cells.iter().filter(|c| c.1 < c.2).collect();
    assert!(!seeded.is_empty(), "no step was seeded: {cells:?}");
    assert!(seeded.iter().all(|c| c.1 <= 50), "{cells:?}");
}
