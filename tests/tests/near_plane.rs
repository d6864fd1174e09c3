//! The camera inside the volume, or with its near plane through it: both reprojectors, one test
//! body run per backend (as vello generates its scene tests). Points between the eye plane and
//! the near plane warp to window coordinates that grow without bound as they near the eye
//! plane; they, and every mesh triangle they belong to, must be dropped, not drawn and not
//! overflow.
//!
//! The check is against f64 math: each source pixel is unprojected and projected into the
//! target in f64; what may be drawn is the pixels of points in front of the near plane, and
//! for the mesh the pixel boxes of quads (or triangles) whose corners are all in front, each
//! grown by one pixel for f32 rounding and the rasterizer's edge rule. (The window-coordinate
//! overflow itself is tested where it can be hit deterministically: the unit tests of
//! `reprojection::reproject`.)

use glam::{DVec2, DVec4};
use render_backend::builtin;
use render_backend::raycast::Reference;
use render_backend::{RenderSettings, TransferFunction};
use reprojection::camera::perspective;
use reprojection::gpu::GpuReprojector;
use reprojection::reproject::{Image, Method, Reprojector};
use reprojection::{Camera, DepthHeuristic, Frame25D, Viewport};
use voxwarp_tests::gpu;

fn source(vp: Viewport) -> Frame25D {
    let vol = builtin::marschner_lobb(48);
    let tf = TransferFunction::from_spec("iso").unwrap();
    let settings = RenderSettings { heuristic: DepthHeuristic::Entry, ..RenderSettings::default() };
    let lut = settings.lut(&tf);
    let cam = Camera::orbit(vol.bounding_radius(), 0.0, 20.0, 0.0, 0.8, 45.0, vp);
    Reference::new(&vol, &lut, &settings).render(&cam).frame
}

/// Targets inside the volume's bounding sphere (distance scale < sin 22.5° ≈ 0.38), looking in
/// several directions, and one outside whose near plane passes through the volume's centre.
fn targets(radius: f64, vp: Viewport) -> Vec<(String, Camera)> {
    let mut out = Vec::new();
    for d in [0.02, 0.08, 0.2, 0.35] {
        for yaw in [0.0, 35.0, 120.0, 180.0] {
            out.push((format!("inside d={d} yaw={yaw}"), Camera::orbit(radius, yaw, 20.0, 0.0, d, 45.0, vp)));
        }
    }
    let mut wall = Camera::orbit(radius, 10.0, 20.0, 0.0, 0.8, 45.0, vp);
    let dist = radius / (22.5f64).to_radians().sin() * 0.8;
    wall.proj = perspective(45f64.to_radians(), vp.aspect(), dist, dist + 2.0 * radius);
    out.push(("near plane through the centre".into(), wall));
    out
}

/// Target clip position of every source pixel with depth (f64), or `None` for holes.
fn warp_f64(f: &Frame25D, t: &Camera) -> Vec<Option<DVec4>> {
    let inv = f.camera().view_proj().inverse();
    let to_target = t.view_proj();
    (0..f.pixel_count())
        .map(|i| {
            let z = f.window_z(i)?;
            let (col, row) = ((i % f.width as usize) as u32, (i / f.width as usize) as u32);
            let ndc = f.viewport.window_to_ndc(f.viewport.pixel_center(col, row));
            let obj = inv * DVec4::new(ndc.x, ndc.y, z, 1.0);
            Some(to_target * (obj / obj.w))
        })
        .collect()
}

fn in_front(c: &DVec4) -> bool {
    c.w > 0.0 && c.z >= 0.0 && c.z <= c.w
}

/// Target window position of a clip position.
fn window(t: &Camera, c: &DVec4) -> DVec2 {
    let vp = &t.viewport;
    DVec2::new(vp.l + (c.x / c.w + 1.0) * 0.5 * vp.w, vp.b + (c.y / c.w + 1.0) * 0.5 * vp.h)
}

/// Marks the target pixels of the window box [lo, hi] grown by one pixel.
fn mark(allowed: &mut [bool], t: &Camera, lo: DVec2, hi: DVec2) {
    let (w, h) = (t.viewport.width() as i64, t.viewport.height() as i64);
    let top = t.viewport.b + t.viewport.h;
    let (c0, c1) = ((lo.x - t.viewport.l).floor() as i64 - 1, (hi.x - t.viewport.l).floor() as i64 + 1);
    let (r0, r1) = ((top - hi.y).floor() as i64 - 1, (top - lo.y).floor() as i64 + 1);
    if c1 < 0 || r1 < 0 || c0 >= w || r0 >= h || (c1 - c0) * (r1 - r0) > 4096 {
        return;
    }
    for r in r0.max(0)..=r1.min(h - 1) {
        for c in c0.max(0)..=c1.min(w - 1) {
            allowed[(r * w + c) as usize] = true;
        }
    }
}

/// (pixels a correct warp may fill, source points between the eye and the near plane).
fn allowed(f: &Frame25D, t: &Camera, method: Method) -> (Vec<bool>, usize) {
    let clip = warp_f64(f, t);
    let n = t.viewport.width() as usize * t.viewport.height() as usize;
    let mut ok = vec![false; n];
    let behind_near = clip.iter().flatten().filter(|c| c.w > 0.0 && c.z < 0.0).count();
    for c in clip.iter().flatten().filter(|c| in_front(c)) {
        let p = window(t, c);
        mark(&mut ok, t, p, p);
    }
    if method == Method::Mesh {
        let w = f.width as usize;
        for row in 0..f.height as usize - 1 {
            for col in 0..w - 1 {
                let corners: Vec<DVec2> =
                    [row * w + col, row * w + col + 1, (row + 1) * w + col, (row + 1) * w + col + 1]
                        .iter()
                        .filter_map(|&i| clip[i].filter(in_front).map(|c| window(t, &c)))
                        .collect();
                if corners.len() >= 3 {
                    let lo = corners.iter().fold(DVec2::INFINITY, |a, b| a.min(*b));
                    let hi = corners.iter().fold(DVec2::NEG_INFINITY, |a, b| a.max(*b));
                    mark(&mut ok, t, lo, hi);
                }
            }
        }
    }
    (ok, behind_near)
}

/// The one body, for any backend's warp.
fn nothing_is_drawn_from_behind_the_near_plane(
    backend: &str,
    mut warp: impl FnMut(&Frame25D, &Camera, Method) -> Image,
) {
    let vp = Viewport::new(96, 72);
    let src = source(vp);
    let radius = builtin::marschner_lobb(48).bounding_radius();
    let mut cases_with_points_behind = 0;
    for (name, t) in targets(radius, vp) {
        for method in Method::ALL {
            let img = warp(&src, &t, method);
            let (ok, behind) = allowed(&src, &t, method);
            cases_with_points_behind += (behind > 0) as usize;
            let bad = (0..img.hole.len()).filter(|&i| !img.hole[i] && !ok[i]).count();
            assert_eq!(
                bad, 0,
                "{backend} {method}, {name}: {bad} pixels drawn where only points behind the near plane land"
            );
            assert!(
                img.depth.iter().zip(&img.hole).all(|(z, h)| *h || (0.0..=1.0).contains(z)),
                "{backend} {method}, {name}"
            );
        }
    }
    // The cases do put points between the eye and the near plane.
    assert!(cases_with_points_behind >= 10, "{backend}: only {cases_with_points_behind} cases test the near plane");
    // And a camera just inside still sees what is in front of it.
    let t = Camera::orbit(radius, 0.0, 20.0, 0.0, 0.35, 45.0, vp);
    let img = warp(&src, &t, Method::Mesh);
    assert!(img.hole_count() < img.hole.len(), "{backend}: a camera just inside sees nothing");
}

#[test]
fn cpu_reprojector_clips_at_the_near_plane() {
    let mut rp = Reprojector::new();
    nothing_is_drawn_from_behind_the_near_plane("cpu", |f, t, m| rp.reproject(f, t, m).clone());
}

#[test]
fn gpu_reprojector_clips_at_the_near_plane() {
    let Some(ctx) = gpu() else { return };
    let mut rp = GpuReprojector::new(&ctx);
    nothing_is_drawn_from_behind_the_near_plane("gpu", |f, t, m| {
        rp.upload(f);
        rp.reproject(t, m).unwrap()
    });
}
