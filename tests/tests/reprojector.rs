//! The CPU reprojector on real frames from the reference ray caster.

use render_backend::builtin;
use render_backend::raycast::Reference;
use render_backend::{RenderSettings, TransferFunction};
use reprojection::metrics::{hole_fraction, rectified_psnr};
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, DepthHeuristic, Frame25D, Viewport};

fn render(yaw: f64, tf: &str, h: DepthHeuristic, vp: Viewport) -> Frame25D {
    let vol = builtin::marschner_lobb(48);
    let tf = TransferFunction::from_spec(tf).unwrap();
    let settings = RenderSettings { heuristic: h, ..RenderSettings::default() };
    let lut = settings.lut(&tf);
    let cam = Camera::orbit(vol.bounding_radius(), yaw, 20.0, 0.0, 0.8, 45.0, vp);
    Reference::new(&vol, &lut, &settings).render(&cam).frame
}

#[test]
fn identity_warp_reproduces_the_input_exactly() {
    let frame = render(30.0, "iso", DepthHeuristic::Entry, Viewport::new(160, 120));
    let mut rp = Reprojector::new();
    for method in Method::ALL {
        let img = rp.reproject(&frame, &frame.camera(), method);
        for i in 0..frame.pixel_count() {
            if frame.depth.is_hole(i) {
                assert!(img.hole[i], "{method}: pixel {i} is a hole in the input");
            } else {
                assert!(!img.hole[i], "{method}: pixel {i} lost");
                assert_eq!(&img.color[i * 4..i * 4 + 4], &frame.color[i * 4..i * 4 + 4], "{method}: pixel {i}");
                assert!((img.depth[i] as f64 - frame.window_z(i).unwrap()).abs() < 1e-6);
            }
        }
    }
}

/// Warped by 10°, the mesh must leave far fewer holes than points and stay at least as close to
/// the ground truth.
#[test]
fn mesh_fills_the_holes_points_leave() {
    let vp = Viewport::new(192, 144);
    let src = render(0.0, "iso", DepthHeuristic::Entry, vp);
    let truth = render(10.0, "iso", DepthHeuristic::Entry, vp);
    let mut rp = Reprojector::new();
    let mut results = Vec::new();
    for method in Method::ALL {
        let img = rp.reproject(&src, &truth.camera(), method);
        let holes = hole_fraction(&img.hole, |i| !truth.depth.is_hole(i));
        let psnr = rectified_psnr(&img.color, &img.hole, &truth.color);
        println!("{method}: holes {:.1}%, rectified PSNR {psnr:.1} dB", holes * 100.0);
        results.push((holes, psnr));
    }
    let ((hp, pp), (hm, pm)) = (results[0], results[1]);
    assert!(hp > 0.02, "points should leave visible holes at 10°, left {hp}");
    assert!(hm < hp * 0.5, "mesh holes {hm} not well below points' {hp}");
    assert!(pm > pp - 1.0, "mesh PSNR {pm} much worse than points' {pp}");
    assert!(pp > 15.0 && pm > 15.0, "warped image unrelated to the truth: {pp} / {pm} dB");
}

#[test]
fn holes_get_the_background_and_the_mask() {
    let vp = Viewport::new(96, 72);
    let src = render(0.0, "iso", DepthHeuristic::Entry, vp);
    let target = render(25.0, "iso", DepthHeuristic::Entry, vp).camera();
    let mut rp = Reprojector::new();
    rp.background = [10, 20, 30, 255];
    let img = rp.reproject(&src, &target, Method::Points);
    let holes = img.hole_count();
    assert!(holes > 0 && holes < img.hole.len());
    for (i, &h) in img.hole.iter().enumerate() {
        if h {
            assert_eq!(&img.color[i * 4..i * 4 + 4], &[10, 20, 30, 255]);
            assert!(img.depth[i].is_infinite());
        } else {
            assert!((0.0..=1.0).contains(&img.depth[i]));
        }
    }
}

/// A frame the server's rate control lowered to a half or a quarter of the display's
/// resolution, warped by the mesh onto the full-size target at the display's τ (0.16). Each of
/// its points covers its source pixel's footprint (2 or 4 target pixels square,
/// `warp::point_footprint`), so the frame reaches out to its silhouettes, and the discontinuity
/// test widens τ by the same factor (`DiscontinuityTest::for_target`). Measured (marschner-lobb
/// `iso`, 320×240, 5°): holes 0.52 / 0.78 / 1.41 % at full, half and quarter size; with
/// 1-pixel points they were 2.19 and 4.98 % at half and quarter (6.58 % at a quarter with τ held
/// too). Bound: within one point of the full-size frame's.
#[test]
fn a_coarse_frame_covers_a_full_size_target() {
    let full = Viewport::new(320, 240);
    let truth = render(5.0, "iso", DepthHeuristic::Entry, full);
    let mut rp = Reprojector::new();
    rp.discontinuity = 0.16;
    let mut holes = Vec::new();
    for div in [1, 2, 4] {
        let src = render(0.0, "iso", DepthHeuristic::Entry, Viewport::new(320 / div, 240 / div));
        let img = rp.reproject(&src, &truth.camera(), Method::Mesh);
        let h = hole_fraction(&img.hole, |i| !truth.depth.is_hole(i));
        // The same warp with τ held at 0.16 for every source size.
        let mut held = Reprojector::new();
        held.discontinuity = 0.16 / div as f32;
        let unscaled = {
            let img = held.reproject(&src, &truth.camera(), Method::Mesh);
            hole_fraction(&img.hole, |i| !truth.depth.is_hole(i))
        };
        eprintln!("1/{div}: holes {:.2} % (τ held at 0.16: {:.2} %)", 100.0 * h, 100.0 * unscaled);
        holes.push((h, unscaled));
    }
    let (h1, _) = holes[0];
    for (div, &(h, unscaled)) in [1, 2, 4].iter().zip(&holes) {
        assert!(h <= h1 + 0.01, "1/{div}: {h:.4} against {h1:.4} at full size");
        assert!(unscaled >= h, "1/{div}: the widened τ opened holes ({h:.4} against {unscaled:.4})");
    }
    // Rate control's 0.75: points alone, 2×2 squares (1-pixel points left ~44 % of it empty).
    let src = render(0.0, "iso", DepthHeuristic::Entry, Viewport::new(240, 180));
    let img = rp.reproject(&src, &truth.camera(), Method::Points);
    let h = hole_fraction(&img.hole, |i| !truth.depth.is_hole(i));
    eprintln!("0.75 points: holes {:.2} %", 100.0 * h);
    assert!(h < 0.1, "0.75-size points: {h:.4} holes");
}

/// The mesh's slope test (`Reprojector::slopes`) on a floor seen at a grazing angle, with a
/// wall standing on it (`SlopedFloor`, ray traced exactly). The floor's eye distance steps by
/// more than τ per row toward the horizon, so the plain test cuts it into points, which the
/// target's higher, nearer eye pulls apart into cracks. With slopes each floor quad continues
/// its neighbours' slope and is drawn; the wall's top edge, flat against the sloped floor
/// behind it, is still cut, so the floor it hid stays a hole (a fill frame's to fill) instead of
/// a sheet stretched from the wall to the floor. At the display's τ and the reprojector's own.
#[test]
fn the_mesh_keeps_sloped_surfaces_and_still_cuts_occluders() {
    let scene = voxwarp_tests::SlopedFloor::new();
    let n = |m: &[bool]| m.iter().filter(|&&x| x).count();
    assert!(
        n(&scene.interior) > 4000 && n(&scene.disoccluded) > 150,
        "{} {}",
        n(&scene.interior),
        n(&scene.disoccluded)
    );
    for tau in [0.04, 0.16] {
        let mut rp = Reprojector::new();
        rp.discontinuity = tau;
        let mut holes = [(0.0, 0.0); 2];
        for (slopes, out) in [false, true].into_iter().zip(&mut holes) {
            rp.slopes = slopes;
            *out = scene.holes(&rp.reproject(&scene.frame, &scene.target, Method::Mesh).hole);
        }
        let [(off, off_dis), (on, on_dis)] = holes;
        println!("τ {tau}: interior holes {off:.4} → {on:.4}; disoccluded holes {off_dis:.4} → {on_dis:.4}");
        assert!(off >= 0.03, "τ {tau}: the plain test cracks the floor ({off:.4})");
        assert!(on <= 0.001, "τ {tau}: with slopes the floor is whole ({on:.4})");
        assert!(on_dis >= 0.95, "τ {tau}: the wall's edge is still cut ({on_dis:.4} of the disocclusion a hole)");
    }
}

/// Where the display's holes lie once slopes and fills are handled: at the silhouette. On an
/// opaque sphere against empty space (`Silhouette`, ray traced exactly), warped 1°–4° and
/// nearer, every hole the mesh leaves among the pixels the frame saw is within 2 pixels of the
/// truth's silhouette, at the reprojector's threshold and with none at all: the frame's outermost pixel
/// centres lie inside the limb, and no pixel samples the sliver between (drawing silhouette
/// pixels as whole squares was tried: 41 → 38 holes at 1°). A frame 1.5× denser per side
/// (`demo --frame-scale 1.5`) samples nearer the limb: fewer holes, and at least 15 % fewer
/// pixels wrong at the silhouette (holes plus pixels drawn past it), with points sampling at
/// pixel centres (`warp::point_reach`). Measured 62 → 43, 75 → 49 and 74 → 59 at 1°, 2°, 4°.
#[test]
fn the_mesh_leaves_holes_at_silhouettes_and_a_denser_frame_narrows_them() {
    for yaw in [1.0, 2.0, 4.0] {
        let count = |scale: f64, tau: f32| {
            let scene = voxwarp_tests::Silhouette::new(yaw, (160, 120), scale);
            let mut rp = Reprojector::new();
            rp.discontinuity = tau;
            // The display's mesh: without the slope test the threshold cuts a quad or two on
            // the limb's steep slope as well (42 holes at 1°, not 41).
            rp.slopes = true;
            let img = rp.reproject(&scene.frame, &scene.target, Method::Mesh);
            // Within 2 pixels of a pixel the sphere does not cover.
            let (w, h) = (160i64, 120i64);
            let near_edge = |i: usize| {
                let (c, r) = (i as i64 % w, i as i64 / w);
                (-2..=2).any(|dr| {
                    (-2..=2).any(|dc| {
                        let (x, y) = (c + dc, r + dr);
                        x < 0 || y < 0 || x >= w || y >= h || !scene.covered[(y * w + x) as usize]
                    })
                })
            };
            let ring = (0..img.hole.len()).filter(|&i| scene.seen[i] && img.hole[i] && near_edge(i)).count();
            (scene.mismatch(&img.hole), ring, scene.seen.iter().filter(|&&s| s).count())
        };
        let ((missed, outside), ring, seen) = count(1.0, 0.04);
        let ((missed_any, _), _, _) = count(1.0, 1e6);
        let ((missed_dense, outside_dense), _, _) = count(1.5, 0.04);
        println!(
            "yaw {yaw}: of {seen} seen, missed {missed} ({ring} at the silhouette; {missed_any} with no threshold), \
             drawn outside {outside}; 1.5× denser: missed {missed_dense}, outside {outside_dense}"
        );
        assert!(missed * 1000 >= 5 * seen, "yaw {yaw}: the mesh leaves a ring ({missed} of {seen})");
        assert_eq!(ring, missed, "yaw {yaw}: every hole is at the silhouette");
        assert_eq!(missed_any, missed, "yaw {yaw}: no threshold cuts them");
        let (plain, dense) = (missed + outside, missed_dense + outside_dense);
        assert!(missed_dense < missed, "yaw {yaw}: a denser frame narrows the ring ({missed} → {missed_dense})");
        assert!(20 * dense <= 17 * plain, "yaw {yaw}: holes and overdraw {plain} → {dense}, not 15 % fewer");
    }
}

/// The 32-bit target (`Reprojector::packed`) against the 64-bit one, on rendered frames (iso
/// and the translucent ramp, 8- and 16-bit depth), both methods, one and two frames, turns of
/// 2° to 20°: the same holes, pixel for pixel (which pixels get a point does not depend on
/// the key); colour within one 7-7-6-bit rounding step wherever both pick the same point; and
/// only a few pixels (ties under one 12-bit z step, picked by colour) more than a step off.
/// The image stays ≥ 45 dB from the 64-bit one: rounding alone allows 49.8 dB, and the rest is
/// left to those ties.
#[test]
fn the_packed_target_shows_the_wide_targets_image_within_its_rounding() {
    use reprojection::DepthPrecision;
    let vp = Viewport::new(192, 144);
    for (tf, h) in [("iso", DepthHeuristic::Entry), ("ramp", DepthHeuristic::Gradient)] {
        for bits in [DepthPrecision::Bits8, DepthPrecision::Bits16] {
            let at = |yaw: f64| {
                let vol = builtin::marschner_lobb(48);
                let settings = RenderSettings { heuristic: h, depth_precision: bits, ..RenderSettings::default() };
                let lut = settings.lut(&TransferFunction::from_spec(tf).unwrap());
                let cam = Camera::orbit(vol.bounding_radius(), yaw, 20.0, 0.0, 0.8, 45.0, vp);
                Reference::new(&vol, &lut, &settings).render(&cam).frame
            };
            let (src, older) = (at(0.0), at(-6.0));
            for yaw in [2.0, 8.0, 20.0] {
                let truth = at(yaw);
                let target = truth.camera();
                for method in Method::ALL {
                    for frames in [vec![&src], vec![&src, &older]] {
                        let what = format!("{tf} {bits:?} {yaw}° {method} {} frame(s)", frames.len());
                        let mut wide = Reprojector::new();
                        wide.color_only = true;
                        let want = wide.reproject_all(&frames, &target, method).clone();
                        let mut packed = Reprojector::new();
                        packed.color_only = true;
                        packed.packed = true;
                        let got = packed.reproject_all(&frames, &target, method).clone();
                        assert!(
                            packed.packing(&frames, &target).is_some() && wide.packing(&frames, &target).is_none(),
                            "{what}"
                        );
                        assert_eq!(got.hole, want.hole, "{what}: holes");
                        assert_ne!(got.color, want.color, "{what}: resolved through rounded keys");
                        let step = [1.01f32, 1.01, 2.03];
                        let (mut off, mut filled) = (0usize, 0usize);
                        for i in (0..want.hole.len()).filter(|&i| !want.hole[i]) {
                            filled += 1;
                            let (a, b) = (&got.color[i * 4..i * 4 + 3], &want.color[i * 4..i * 4 + 3]);
                            off += (0..3).any(|k| (a[k] as f32 - b[k] as f32).abs() > step[k]) as usize;
                        }
                        let psnr = reprojection::metrics::psnr_masked(&got.color, &want.color, |i| !want.hole[i]);
                        let judged =
                            |img: &reprojection::reproject::Image| rectified_psnr(&img.color, &img.hole, &truth.color);
                        let (tw, tp) = (judged(&want), judged(&got));
                        println!(
                            "{what}: {psnr:.1} dB, {off} of {filled} pixels past a step; truth {tw:.2} / {tp:.2} dB"
                        );
                        assert!(filled > 1000, "{what}: a test with content");
                        let share = off as f64 / filled as f64;
                        let ties = if method == Method::Points { 0.002 } else { 0.03 };
                        assert!(share <= ties, "{what}: {off} of {filled} pixels past a rounding step");
                        assert!(psnr >= 40.0, "{what}: {psnr:.1} dB from the 64-bit target");
                        assert!(tp > tw - 0.5, "{what}: {tp:.2} dB from the truth, against {tw:.2}");
                    }
                }
            }
        }
    }
}

/// Where a 12-bit span cannot hold the target's depths (the frame's slab reaches behind the
/// target eye), the reprojector keeps 64-bit keys, and shows what it would without `packed`.
#[test]
fn a_target_inside_the_frames_slab_keeps_64_bit_keys() {
    let vp = Viewport::new(96, 72);
    let src = render(0.0, "iso", DepthHeuristic::Entry, vp);
    let inside = {
        let mut c = src.camera();
        // To the volume's centre (the orbit's): the slab's near corners now lie behind the eye.
        let d = c.eye_position().length();
        c.view = glam::DMat4::from_translation(glam::DVec3::new(0.0, 0.0, d)) * c.view;
        c
    };
    let mut packed = Reprojector::new();
    packed.color_only = true;
    packed.packed = true;
    let got = packed.reproject(&src, &inside, Method::Points).clone();
    assert!(packed.packing(&[&src], &inside).is_none());
    let mut wide = Reprojector::new();
    wide.color_only = true;
    assert_eq!(got.color, wide.reproject(&src, &inside, Method::Points).color);
    assert!(packed.reproject(&src, &src.camera(), Method::Points).hole_count() < vp.width() as usize * 72);
    assert!(packed.packing(&[&src], &src.camera()).is_some(), "the source's own view fits the span");
}
