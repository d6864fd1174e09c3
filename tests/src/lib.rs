//! Helpers shared by the integration tests.

use render_backend::io::brainsmall_path;
use render_backend::raycast::Gradient;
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
        // The smooth gradient's 8 corners, lit at the display (normals compared too).
        (
            "shaded smooth deferred",
            RenderSettings {
                shading: Some(Shading::default()),
                gradient: Gradient::Smooth,
                lighting: reprojection::shading::Lighting::Display,
                heuristic: DepthHeuristic::Peak,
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

/// The window z of an object-space point seen by `cam` (NaN behind its eye).
fn window_z(cam: &reprojection::Camera, p: glam::DVec3) -> f64 {
    cam.project(p).map_or(f64::NAN, |w| w.z)
}

/// A 16-bit frame of `cam` over `range`, ray traced exactly: `hit` gives the surface point, its
/// colour and a tag for the ray through a pixel (origin, unit direction), or none (a hole).
/// Returns the frame and each pixel's tag.
fn traced_frame<T: Clone>(
    cam: &reprojection::Camera,
    range: reprojection::DepthRange,
    hit: impl Fn(glam::DVec3, glam::DVec3) -> Option<(glam::DVec3, [u8; 4], T)>,
) -> (reprojection::Frame25D, Vec<Option<T>>) {
    let mut frame = reprojection::Frame25D::empty(cam, DepthPrecision::Bits16, range);
    let inv = cam.view_proj().inverse();
    let (w, h) = (cam.viewport.width(), cam.viewport.height());
    let mut tags = vec![None; (w * h) as usize];
    for row in 0..h {
        for col in 0..w {
            let (o, dir) = cam.ray_through(&inv, cam.viewport.pixel_center(col, row));
            if let Some((p, rgba, tag)) = hit(o, dir) {
                let i = (row * w + col) as usize;
                let d = (window_z(cam, p) - range.near) / (range.far - range.near);
                frame.depth.set_code(i, DepthPrecision::Bits16.quantize(d));
                frame.color[i * 4..i * 4 + 4].copy_from_slice(&rgba);
                tags[i] = Some(tag);
            }
        }
    }
    (frame, tags)
}

/// A floor seen at a grazing angle, with a wall standing on it: ray traced exactly (no volume),
/// for the mesh's slope test. From the source eye (1 above the floor, looking along it) the
/// floor's eye distance grows by more than τ per pixel row toward the horizon; the target eye
/// (higher, nearer, looking down) magnifies those rows, and sees the floor behind the wall's top
/// edge, which the source could not.
pub struct SlopedFloor {
    pub frame: reprojection::Frame25D,
    pub target: reprojection::Camera,
    /// Target pixels whose surface the source saw, away from the source's edges and the wall's
    /// silhouette (2 source pixels): a warp should leave none of them a hole.
    pub interior: Vec<bool>,
    /// Target pixels showing floor the wall hid from the source: holes, or a fill frame's.
    pub disoccluded: Vec<bool>,
}

impl SlopedFloor {
    /// Eye distance from which the floor's rows step by more than the display's τ.
    const FLOOR_END: f64 = 40.0;

    /// The nearest surface along a ray: (distance, 0 floor | 1 wall, hit point).
    fn hit(o: glam::DVec3, dir: glam::DVec3) -> Option<(f64, u8, glam::DVec3)> {
        let mut best: Option<(f64, u8, glam::DVec3)> = None;
        let mut take = |t: f64, what: u8| {
            if t > 1e-9 && best.is_none_or(|b| t < b.0) {
                best = Some((t, what, o + dir * t));
            }
        };
        if dir.y < 0.0 {
            let t = (-1.0 - o.y) / dir.y;
            let p = o + dir * t;
            if p.x.abs() <= 20.0 && (-Self::FLOOR_END..=-1.5).contains(&p.z) {
                take(t, 0);
            }
        }
        if dir.z != 0.0 {
            let t = (-6.0 - o.z) / dir.z;
            let p = o + dir * t;
            if p.x.abs() <= 0.6 && (-1.0..=0.3).contains(&p.y) {
                take(t, 1);
            }
        }
        best
    }

    fn color(what: u8, p: glam::DVec3) -> [u8; 4] {
        match what {
            0 => [(100.0 + 60.0 * (p.x * 2.0).sin()) as u8, (120.0 + 80.0 * (p.z * 0.7).sin()) as u8, 60, 255],
            _ => [220, 40, 30, 255],
        }
    }

    pub fn new() -> Self {
        use glam::DVec3;
        use reprojection::{camera, Camera, DepthRange, Viewport};
        let vp = Viewport::new(160, 120);
        let src = Camera {
            view: camera::look_at(DVec3::ZERO, DVec3::new(0.0, 0.0, -1.0), DVec3::Y),
            proj: camera::perspective(60f64.to_radians(), vp.aspect(), 0.5, 60.0),
            viewport: vp,
        };
        let target =
            Camera { view: camera::look_at(DVec3::new(0.0, 1.2, -2.0), DVec3::new(0.0, -1.0, -16.0), DVec3::Y), ..src };
        let range = DepthRange {
            near: window_z(&src, DVec3::new(0.0, 0.0, -1.0)),
            far: window_z(&src, DVec3::new(0.0, 0.0, -45.0)),
        };
        let (frame, seen) =
            traced_frame(&src, range, |o, dir| Self::hit(o, dir).map(|(_, what, p)| (p, Self::color(what, p), what)));
        let cast = |cam: &Camera, col: u32, row: u32| {
            let (o, dir) = cam.ray_through(&cam.view_proj().inverse(), cam.viewport.pixel_center(col, row));
            Self::hit(o, dir)
        };
        let (w, h) = (vp.width(), vp.height());
        let n = (w * h) as usize;
        let (mut interior, mut disoccluded) = (vec![false; n], vec![false; n]);
        let src_eye = src.eye_position();
        for row in 0..h {
            for col in 0..w {
                let i = (row * w + col) as usize;
                let Some((_, what, p)) = cast(&target, col, row) else { continue };
                let Some(win) = src.project(p) else { continue };
                let (x, y) = (win.x, vp.h - win.y);
                if !(2.0..vp.w - 2.0).contains(&x) || !(2.0..vp.h - 2.0).contains(&y) || p.z < -Self::FLOOR_END + 2.0 {
                    continue;
                }
                let to_p = p - src_eye;
                let hidden =
                    Self::hit(src_eye, to_p.normalize()).is_some_and(|(t, _, _)| t < to_p.length() * (1.0 - 1e-6));
                if hidden {
                    disoccluded[i] = true;
                    continue;
                }
                // Away from silhouettes: the source's 5×5 pixels around it see the same surface.
                let (c, r) = (x.floor() as i64, y.floor() as i64);
                let same =
                    (-2..=2).all(|dr| (-2..=2).all(|dc| seen[((r + dr) * w as i64 + c + dc) as usize] == Some(what)));
                interior[i] = same;
            }
        }
        Self { frame, target, interior, disoccluded }
    }

    /// (holes among the interior pixels, holes among the disoccluded ones), as fractions.
    pub fn holes(&self, hole: &[bool]) -> (f64, f64) {
        let frac = |mask: &[bool]| {
            let n = mask.iter().filter(|&&m| m).count();
            mask.iter().zip(hole).filter(|(&m, &h)| m && h).count() as f64 / n.max(1) as f64
        };
        (frac(&self.interior), frac(&self.disoccluded))
    }
}

impl Default for SlopedFloor {
    fn default() -> Self {
        Self::new()
    }
}

/// An opaque sphere against empty space, ray traced exactly (no volume): a frame of it, a
/// target eye turned and moved from the frame's, and which target pixels the sphere covers
/// there. The frame's outermost pixel centres lie inside the true limb, and the sliver between
/// is sampled by none: warped, it is a ring of holes at the target's silhouette.
pub struct Silhouette {
    pub frame: reprojection::Frame25D,
    pub target: reprojection::Camera,
    /// Target pixels whose centre's ray hits the sphere.
    pub covered: Vec<bool>,
    /// Those of them on the half the frame's eye sees (the rest are disoccluded: no warp of
    /// this frame can show them).
    pub seen: Vec<bool>,
}

impl Silhouette {
    /// `yaw_deg` turns the target eye about the sphere; `size` is the target's, and the frame
    /// has `frame_scale` times as many pixels per side.
    pub fn new(yaw_deg: f64, size: (u32, u32), frame_scale: f64) -> Self {
        use glam::DVec3;
        use reprojection::{Camera, DepthRange, Viewport};
        let target_vp = Viewport::new(size.0, size.1);
        let vp = target_vp.denser(frame_scale);
        let src = Camera::orbit(1.0, 0.0, 0.0, 0.0, 2.0, 45.0, vp);
        let target = Camera::orbit(1.0, yaw_deg, 0.3 * yaw_deg, 0.0, 1.9, 45.0, target_vp);
        // |o + t d| = 1, d unit.
        let sphere = |o: DVec3, d: DVec3| {
            let b = o.dot(d);
            let disc = b * b - (o.length_squared() - 1.0);
            (disc >= 0.0).then(|| o + d * (-b - disc.sqrt()))
        };
        let hit = |cam: &Camera, col: u32, row: u32| {
            let (o, d) = cam.ray_through(&cam.view_proj().inverse(), cam.viewport.pixel_center(col, row));
            sphere(o, d)
        };
        let eye = src.eye_position();
        let range = DepthRange {
            near: window_z(&src, eye + (DVec3::ZERO - eye).normalize() * (eye.length() - 1.05)),
            far: window_z(&src, eye + (DVec3::ZERO - eye).normalize() * (eye.length() + 0.05)),
        };
        let (frame, _) = traced_frame(&src, range, |o, d| {
            sphere(o, d).map(|p| (p, [(120.0 + 100.0 * p.y) as u8, 150, 100, 255], ()))
        });
        let (tw, th) = (size.0, size.1);
        let hits: Vec<_> =
            (0..th).flat_map(|row| (0..tw).map(move |col| (col, row))).map(|(c, r)| hit(&target, c, r)).collect();
        let covered = hits.iter().map(|p| p.is_some()).collect();
        // The unit sphere's normal at p is p: seen from `eye` where it faces it.
        let seen = hits.iter().map(|p| p.is_some_and(|p| p.dot(eye - p) > 0.0)).collect();
        Self { frame, target, covered, seen }
    }

    /// (seen pixels the warp left holes, empty pixels it drew), as counts.
    pub fn mismatch(&self, hole: &[bool]) -> (usize, usize) {
        let missing = self.seen.iter().zip(hole).filter(|(&c, &h)| c && h).count();
        let extra = self.covered.iter().zip(hole).filter(|(&c, &h)| !c && !h).count();
        (missing, extra)
    }
}
