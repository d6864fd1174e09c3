//! The warp chain on hard cases: the f32 hand-off (one composed matrix, applied in f32) against
//! an f64 reference that applies each factor of W = MV⁻¹ · PR⁻¹ · D⁻¹ · V⁻¹ in turn.
//!
//! Tolerances: window x, y in pixels and window z absolute. A well-conditioned chain applied in
//! f32 to window coordinates below 2048 loses a few ulps of 2048 (≈ 1e-4 px), so 2e-3 px and
//! 1e-5 in z leave an order of magnitude of headroom yet catch any f32 composition (which is off
//! by whole pixels far from the origin; see `far_from_origin`).

use glam::{DMat4, DVec3, DVec4};
use reprojection::camera::{look_at, off_axis_from_fov, off_axis_from_screen, perspective};
use reprojection::warp::{inverse_depth_range, inverse_viewport, WarpChain};
use reprojection::{Camera, DepthRange, Fov, Viewport};

const XY_TOL: f64 = 2e-3;
const Z_TOL: f64 = 1e-5;

/// Each factor in turn, in f64.
fn reference(src: &Camera, range: &DepthRange, dst: &Camera, x: f64, y: f64, d: f64) -> Option<DVec3> {
    let mut p = inverse_viewport(&src.viewport) * DVec4::new(x, y, d, 1.0);
    p = inverse_depth_range(range) * p;
    p = src.proj.inverse() * p;
    p /= p.w;
    p = src.view.inverse() * p;
    let clip = dst.proj * dst.view * p;
    if clip.w <= 0.0 {
        return None;
    }
    let ndc = clip.truncate() / clip.w;
    let vp = dst.viewport;
    Some(DVec3::new(vp.l + (ndc.x + 1.0) * 0.5 * vp.w, vp.b + (ndc.y + 1.0) * 0.5 * vp.h, ndc.z))
}

/// Largest (xy, z) error over a grid of source pixels and depths; also the count compared.
fn max_error(src: &Camera, range: &DepthRange, dst: &Camera) -> (f64, f64, usize) {
    let chain = WarpChain::between(src, range, dst);
    let m = chain.window_matrix();
    let (mut exy, mut ez, mut n) = (0f64, 0f64, 0);
    let vp = src.viewport;
    for row in (0..vp.height()).step_by(7) {
        for col in (0..vp.width()).step_by(7) {
            for d in [0.0, 0.1, 0.37, 0.5, 0.81, 1.0] {
                let win = vp.pixel_center(col, row);
                let Some(r) = reference(src, range, dst, win.x, win.y, d) else { continue };
                if r.z < 0.0 || r.z > 1.0 {
                    continue; // clipped by the target's near or far plane
                }
                let got = m.apply(win.x as f32, win.y as f32, d as f32).expect("in front in f64, so in f32");
                assert!(got.iter().all(|v| v.is_finite()), "non-finite result {got:?}");
                exy = exy.max((got[0] as f64 - r.x).abs()).max((got[1] as f64 - r.y).abs());
                ez = ez.max((got[2] as f64 - r.z).abs());
                n += 1;
            }
        }
    }
    (exy, ez, n)
}

fn orbit(yaw: f64, near_far: Option<(f64, f64)>, vp: Viewport) -> Camera {
    let mut c = Camera::orbit(0.87, yaw, 10.0, 0.0, 1.0, 45.0, vp);
    if let Some((n, f)) = near_far {
        c.proj = perspective(45f64.to_radians(), vp.aspect(), n, f);
    }
    c
}

fn range_of(c: &Camera) -> DepthRange {
    DepthRange::of_box(&c.view_proj(), DVec3::splat(-0.5), DVec3::splat(0.5)).unwrap()
}

fn check(name: &str, src: &Camera, range: &DepthRange, dst: &Camera, xy_tol: f64, z_tol: f64) {
    let (exy, ez, n) = max_error(src, range, dst);
    println!("{name}: max error {exy:.2e} px, {ez:.2e} z over {n} points");
    assert!(n > 100, "{name}: only {n} points compared");
    assert!(exy <= xy_tol && ez <= z_tol, "{name}: error {exy:e} px / {ez:e} z over {xy_tol:e} / {z_tol:e}");
}

const HD: Viewport = Viewport { l: 0.0, b: 0.0, w: 1920.0, h: 1080.0 };

#[test]
fn near_far_ratio_of_a_million() {
    let src = orbit(0.0, Some((1e-3, 1e3)), HD);
    let dst = orbit(20.0, Some((1e-3, 1e3)), HD);
    check("near/far 1e6", &src, &range_of(&src), &dst, XY_TOL, Z_TOL);
}

#[test]
fn flat_depth_range() {
    let src = orbit(0.0, None, HD);
    let dst = orbit(10.0, None, HD);
    let z = range_of(&src).near;
    check("a_near == a_far", &src, &DepthRange { near: z, far: z }, &dst, XY_TOL, Z_TOL);
}

#[test]
fn depth_range_touching_the_near_plane() {
    // Camera inside the volume: the box straddles the near plane, so a_near = 0.
    let vp = Viewport::new(640, 480);
    let mk = |eye: DVec3| Camera {
        view: look_at(eye, DVec3::new(0.0, 0.0, -1.0), DVec3::Y),
        proj: perspective(60f64.to_radians(), vp.aspect(), 0.01, 10.0),
        viewport: vp,
    };
    let (src, dst) = (mk(DVec3::new(0.1, 0.0, 0.2)), mk(DVec3::new(0.12, 0.01, 0.19)));
    let range = range_of(&src);
    assert_eq!(range.near, 0.0);
    check("inside the volume", &src, &range, &dst, XY_TOL, Z_TOL);
}

#[test]
fn nearly_edge_on_views() {
    // The target looks along the source's image plane: the source's pixels line up into a sliver.
    let src = orbit(0.0, None, HD);
    for yaw in [80.0, 89.0, 89.9] {
        let dst = orbit(yaw, None, HD);
        check(&format!("edge-on {yaw}°"), &src, &range_of(&src), &dst, XY_TOL, Z_TOL);
    }
}

#[test]
fn far_from_origin() {
    // The same scene moved 1e4 units away: model-view matrices carry huge, cancelling translations.
    let shift = DMat4::from_translation(DVec3::new(1e4, -1e4, 1e4));
    let unshift = shift.inverse();
    let mut src = orbit(0.0, None, HD);
    let mut dst = orbit(15.0, None, HD);
    let range = range_of(&src);
    src.view *= unshift;
    dst.view *= unshift;
    check("1e4 from the origin", &src, &range, &dst, XY_TOL, Z_TOL);
    // Composing in f32 instead (the obvious mistake) is visibly worse: the test can tell.
    let f32_chain = dst.viewport_matrix_f32()
        * dst.proj.as_mat4()
        * dst.view.as_mat4()
        * src.view.as_mat4().inverse()
        * src.proj.as_mat4().inverse()
        * inverse_depth_range(&range).as_mat4()
        * inverse_viewport(&src.viewport).as_mat4();
    let win = src.viewport.pixel_center(960, 540);
    let p = f32_chain * glam::Vec4::new(win.x as f32, win.y as f32, 0.5, 1.0);
    let r = reference(&src, &range, &dst, win.x, win.y, 0.5).unwrap();
    let naive = ((p.x / p.w) as f64 - r.x).abs().max(((p.y / p.w) as f64 - r.y).abs());
    println!("f32 composition: {naive:.3} px");
    assert!(naive > 100.0 * XY_TOL, "f32 composition error {naive} px: the f64 chain would not be needed");
}

trait ViewportMatrix {
    fn viewport_matrix_f32(&self) -> glam::Mat4;
}

impl ViewportMatrix for Camera {
    fn viewport_matrix_f32(&self) -> glam::Mat4 {
        reprojection::warp::viewport(&self.viewport).as_mat4()
    }
}

#[test]
fn asymmetric_off_axis_frusta() {
    // An OpenXR-style asymmetric fov rendered, warped into a powerwall eye.
    let vp = Viewport::new(1440, 1600);
    let fov = Fov { left: -0.94, right: 0.72, up: 0.84, down: -0.97 };
    let src = Camera {
        view: look_at(DVec3::new(0.03, 0.1, 2.2), DVec3::ZERO, DVec3::Y),
        proj: off_axis_from_fov(fov, 0.05, 50.0),
        viewport: vp,
    };
    let (view, proj) = off_axis_from_screen(
        DVec3::new(-1.5, -1.0, -1.0),
        DVec3::new(1.5, -1.0, -1.0),
        DVec3::new(-1.5, 1.0, -1.0),
        DVec3::new(0.4, 0.3, 2.0),
        0.05,
        50.0,
    );
    let dst = Camera { view, proj, viewport: Viewport::new(1920, 1280) };
    check("off-axis", &src, &range_of(&src), &dst, XY_TOL, Z_TOL);
}

#[test]
fn identity_warp_lands_on_the_same_pixel_centre() {
    let src = orbit(33.0, None, HD);
    let range = range_of(&src);
    let m = WarpChain::between(&src, &range, &src).window_matrix();
    for row in (0..1080).step_by(13) {
        for col in (0..1920).step_by(11) {
            let win = src.viewport.pixel_center(col, row);
            for q in [1u16, 77, 128, 255] {
                let d = reprojection::DepthPrecision::Bits8.dequantize(q).unwrap();
                let [x, y, z] = m.apply(win.x as f32, win.y as f32, d as f32).unwrap();
                assert_eq!(src.viewport.window_to_pixel(glam::DVec2::new(x as f64, y as f64)), Some((col, row)));
                assert!((x as f64 - win.x).abs() < 1e-3 && (y as f64 - win.y).abs() < 1e-3);
                assert!((z as f64 - range.window_z(d)).abs() < 1e-6);
            }
        }
    }
}

/// World-space error of quantized depth, 8 against 16 bits, as a function of camera distance.
/// Points along the central ray through the unit box are encoded, quantized, and unprojected in
/// f64; the error is their distance from the true point. Printed as a table (see the README).
#[test]
fn depth_precision_8_vs_16_bits_by_distance() {
    use reprojection::DepthPrecision::{Bits16, Bits8};
    println!("| distance / R | a_near | a_far | 8-bit max error | 16-bit max error | ratio |");
    println!("|---|---|---|---|---|---|");
    let mut last8 = 0.0;
    for scale in [1.0, 2.0, 4.0, 8.0, 16.0] {
        let cam = Camera::orbit(0.87, 0.0, 0.0, 0.0, scale, 45.0, Viewport::new(65, 65));
        let range = range_of(&cam);
        let w = reprojection::warp::unwarp(&cam.view, &cam.proj, &cam.viewport, &range);
        let vp = cam.view_proj();
        let win = cam.viewport.pixel_center(32, 32);
        let mut err = [0f64; 2];
        for k in 0..=1000 {
            let p = DVec3::new(0.0, 0.0, 0.5 - k as f64 / 1000.0); // through the box, front to back
            let clip = vp * p.extend(1.0);
            let d = range.normalize(clip.z / clip.w);
            for (j, prec) in [Bits8, Bits16].into_iter().enumerate() {
                let dq = prec.dequantize(prec.quantize(d)).unwrap();
                let h = w * DVec4::new(win.x, win.y, dq, 1.0);
                let back = h.truncate() / h.w;
                // Compare along the ray only: x, y sit at the pixel centre, not at the true point.
                err[j] = err[j].max((back.z - p.z).abs());
            }
        }
        println!(
            "| {scale} | {:.4} | {:.4} | {:.2e} | {:.2e} | {:.0} |",
            range.near,
            range.far,
            err[0],
            err[1],
            err[0] / err[1]
        );
        // Half a step of 254 (8-bit) or 65534 (16-bit) codes across the box's depth (1 unit),
        // stretched by the perspective nonlinearity of window z, which is largest near the camera.
        assert!(err[0] < 0.5 / 254.0 * 4.0, "8-bit error {} at {scale} R", err[0]);
        assert!(err[1] < 0.5 / 65534.0 * 4.0, "16-bit error {} at {scale} R", err[1]);
        let ratio = err[0] / err[1];
        assert!((100.0..600.0).contains(&ratio), "16 bits should be ~258x finer, got {ratio}");
        if scale >= 4.0 {
            // Far away window z is nearly linear over the box: the error approaches its floor.
            assert!(err[0] <= last8 * 1.05, "8-bit error should not grow with distance here");
        }
        last8 = err[0];
    }
}
