//! Helpers shared by the integration tests.

use render_backend::io::brainsmall_path;
use render_backend::tf::{ControlPoint, TransferFunction};
use render_backend::{io, Compositing, Interp, RenderSettings, Shading, Volume};
use reprojection::{DepthHeuristic, DepthPrecision};
use std::path::PathBuf;

/// The brainsmall MRI, or `None` with a printed reason. Under CI (`CI=true`) a missing file is a
/// failure: the test script installs it.
pub fn brainsmall() -> Option<PathBuf> {
    let p = brainsmall_path();
    if p.exists() {
        return Some(p);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("CI=true but {} is missing: scripts/test.sh installs libvolpack1-dev", p.display());
    }
    eprintln!("SKIP: {} not installed (apt-get install libvolpack1-dev)", p.display());
    None
}

/// The real DICOM samples (pydicom's and pydicom-data's test files) that scripts/test.sh
/// fetches from PyPI: `$VOXWARP_DICOM_DATA`, else `~/.cache/voxwarp/dicom`. Under CI missing
/// files are a failure.
pub fn dicom_samples() -> Option<PathBuf> {
    let p = std::env::var_os("VOXWARP_DICOM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache/voxwarp/dicom"));
    if p.join("pydicom/data/test_files/CT_small.dcm").exists() && p.join("data_store/data/emri_small.dcm").exists() {
        return Some(p);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("CI=true but the DICOM samples are missing under {}: scripts/test.sh fetches them", p.display());
    }
    eprintln!("SKIP: DICOM samples missing under {} (scripts/test.sh fetches them)", p.display());
    None
}

/// A transfer function with the same color and opacity everywhere.
pub fn constant_tf(alpha: f32) -> TransferFunction {
    TransferFunction::new("constant", vec![ControlPoint { x: 0.0, rgba: [1.0, 1.0, 1.0, alpha] }]).unwrap()
}

/// A fresh, empty folder under the system temp dir for one test.
pub fn scratch_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A headless wgpu context, or `None` with a printed reason. Under CI (`CI=true`) a missing
/// adapter is a failure: the test script installs lavapipe (mesa-vulkan-drivers).
pub fn gpu() -> Option<reprojection::gpu::GpuContext> {
    match reprojection::gpu::GpuContext::new() {
        Ok(ctx) => {
            eprintln!("GPU: {}", ctx.describe());
            Some(ctx)
        }
        Err(e) if std::env::var("CI").is_ok_and(|v| v == "true") => panic!("CI=true but {e}"),
        Err(e) => {
            eprintln!("SKIP: {e}");
            None
        }
    }
}

/// The render settings every fast backend is checked against the reference with: both filters,
/// shading, MIP, 16-bit depth at half steps with a two-pass heuristic, and pre-integration.
pub fn setting_cases() -> Vec<(&'static str, RenderSettings)> {
    vec![
        ("trilinear", RenderSettings::default()),
        ("nearest", RenderSettings { interp: Interp::Nearest, heuristic: DepthHeuristic::Entry, ..Default::default() }),
        (
            "shaded",
            RenderSettings {
                shading: Some(Shading::default()),
                heuristic: DepthHeuristic::Threshold,
                ..Default::default()
            },
        ),
        ("mip", RenderSettings { compositing: Compositing::Mip, ..Default::default() }),
        (
            "16-bit half-step",
            RenderSettings {
                depth_precision: DepthPrecision::Bits16,
                step_voxels: 0.5,
                heuristic: DepthHeuristic::EntryExitMean,
                ..Default::default()
            },
        ),
        // Pre-integrated pieces: a step that divides nothing, a two-pass heuristic, and shading.
        ("preintegrated", RenderSettings { preintegrated: true, step_voxels: 1.7, ..Default::default() }),
        (
            "preintegrated shaded",
            RenderSettings {
                preintegrated: true,
                shading: Some(Shading::default()),
                heuristic: DepthHeuristic::Gradient,
                step_voxels: 0.6,
                ..Default::default()
            },
        ),
    ]
}

/// The volumes the fast backends are checked on, each with a transfer function that suits it:
/// every builtin, and brainsmall where installed.
pub fn reference_volumes() -> Vec<(Volume, &'static str)> {
    let mut v: Vec<(Volume, &str)> = [
        ("builtin:marschner-lobb:48", "ramp"),
        ("builtin:nested-spheres:48", "gray"),
        ("builtin:gradient", "translucent"),
        ("builtin:sphere:48", "iso"),
    ]
    .iter()
    .map(|(s, tf)| (io::load(s, &Default::default()).unwrap(), *tf))
    .collect();
    // The wider voxel types, whose gathers and normalization differ: a 12-bit CT-like u16
    // volume, and a float one with negative values (both from u8 builtins, remapped).
    let remap = |spec: &str, f: &dyn Fn(&[u8]) -> render_backend::VoxelData, name: &str| {
        let v = io::load(spec, &Default::default()).unwrap();
        let render_backend::VoxelData::U8(d) = &v.data else { panic!("{spec} is u8") };
        Volume::new(name, name, v.dims, v.spacing, f(d)).unwrap()
    };
    let u16 = remap(
        "builtin:nested-spheres:48",
        &|d| render_backend::VoxelData::U16(d.iter().map(|&x| x as u16 * 16 + 7).collect()),
        "nested-spheres-u16",
    );
    let f32 = remap(
        "builtin:marschner-lobb:48",
        &|d| render_backend::VoxelData::F32(d.iter().map(|&x| x as f32 * 0.013 - 1.2).collect()),
        "marschner-lobb-f32",
    );
    v.push((u16, "gray"));
    v.push((f32, "ramp"));
    if brainsmall().is_some() {
        v.push((io::load("brainsmall", &Default::default()).unwrap(), "iso:0.25"));
    }
    v
}

/// A CA and a server certificate it signed, made in the test (rcgen), as PEM files in `dir`:
/// `ca.pem`, `cert.pem` and `key.pem`, for `names` (DNS names or IP addresses).
pub struct Pki {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

pub fn test_pki(dir: &std::path::Path, names: &[&str]) -> Pki {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
    let key = KeyPair::generate().unwrap();
    let names: Vec<String> = names.iter().map(|n| n.to_string()).collect();
    let cert = CertificateParams::new(names).unwrap().signed_by(&key, &ca).unwrap();
    let pki = Pki { ca: dir.join("ca.pem"), cert: dir.join("cert.pem"), key: dir.join("key.pem") };
    std::fs::write(&pki.ca, ca.pem()).unwrap();
    std::fs::write(&pki.cert, cert.pem()).unwrap();
    std::fs::write(&pki.key, key.serialize_pem()).unwrap();
    pki
}

/// A 41×33×27 volume at anisotropic spacing, with blobs of several densities: rays cross
/// translucent and opaque material, and bricks of odd sizes (the sort-last tests).
pub fn blobs() -> Volume {
    let dims = [41, 33, 27];
    let mut data = Vec::with_capacity(dims.iter().product());
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let p = [x as f64 / 40.0, y as f64 / 32.0, z as f64 / 26.0];
                let blob = |c: [f64; 3], r: f64, v: f64| {
                    let d2: f64 = (0..3).map(|a| (p[a] - c[a]).powi(2)).sum();
                    v * (-d2 / (r * r)).exp()
                };
                let v = blob([0.3, 0.4, 0.5], 0.22, 230.0)
                    + blob([0.7, 0.6, 0.4], 0.15, 160.0)
                    + blob([0.55, 0.3, 0.75], 0.1, 250.0)
                    + 20.0 * (p[0] * 9.0).sin().abs();
                data.push(v.min(255.0) as u8);
            }
        }
    }
    Volume::new("blobs", "blobs", dims, [1.0, 1.3, 1.7], render_backend::VoxelData::U8(data)).unwrap()
}

/// A volume for empty-space skipping: large empty regions on both sides of a visible band (value
/// 0 on one side, 1 on the other, and a transfer function that shows only the values between), so
/// a piece that jumped from one side to the other would integrate the band. A ball and a slab
/// along one face; about half the coarse cells of the skip tree are empty.
pub fn band_volume() -> (render_backend::Volume, render_backend::TransferFunction) {
    use render_backend::tf::ControlPoint;
    use render_backend::{TransferFunction, Volume, VoxelData};
    let n = 96;
    let mut v = vec![0u8; n * n * n];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let d = ((x as f64 - 48.0).powi(2) + (y as f64 - 40.0).powi(2) + (z as f64 - 52.0).powi(2)).sqrt();
                v[(z * n + y) * n + x] = if d < 14.0 || x >= 84 { 255 } else { 0 };
            }
        }
    }
    let vol = Volume::new("band", "band", [n; 3], [1.0; 3], VoxelData::U8(v)).expect("a valid volume");
    let p = |x: f32, a: f32| ControlPoint { x, rgba: [0.9, 0.6, 0.3, a] };
    let tf = TransferFunction::new("band", vec![p(0.0, 0.0), p(0.3, 0.0), p(0.5, 0.6), p(0.7, 0.0), p(1.0, 0.0)])
        .expect("a valid transfer function");
    (vol, tf)
}
