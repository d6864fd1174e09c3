//! The wgpu reprojection pipeline against the CPU reprojector, on real frames from the reference
//! ray caster, run on a real adapter (lavapipe in CI).
//!
//! Tolerances: both warp with the same f32 matrix, but the GPU rasterizes: a point exactly on a
//! pixel edge, or a triangle edge through a pixel centre, may land one pixel over (top-left fill
//! rule against the CPU's inclusive edges), and z ties resolve by draw order instead of by color.
//! So per pixel the images agree except along such edges: hole masks on ≥ 99 % of pixels, and
//! color within 2/255 (interpolation rounding) on ≥ 98 % of pixels drawn by both.

use render_backend::builtin;
use render_backend::raycast::Reference;
use render_backend::{RenderSettings, TransferFunction};
use reprojection::gpu::GpuReprojector;
use reprojection::metrics::{hole_fraction, rectified_psnr};
use reprojection::reproject::{Image, Method, Reprojector};
use reprojection::{Camera, DepthHeuristic, DepthPrecision, Frame25D, Viewport};
use voxwarp_tests::gpu;

fn render(yaw: f64, tf: &str, precision: DepthPrecision, vp: Viewport) -> Frame25D {
    let vol = builtin::marschner_lobb(48);
    let tf = TransferFunction::from_spec(tf).unwrap();
    let settings =
        RenderSettings { heuristic: DepthHeuristic::Entry, depth_precision: precision, ..RenderSettings::default() };
    let lut = settings.lut(&tf);
    let cam = Camera::orbit(vol.bounding_radius(), yaw, 20.0, 0.0, 0.8, 45.0, vp);
    Reference::new(&vol, &lut, &settings).render(&cam).frame
}

/// (hole masks agree, color within 2/255 where both drew).
fn agreement(a: &Image, b: &Image) -> (f64, f64) {
    let n = a.hole.len();
    let holes = (0..n).filter(|&i| a.hole[i] == b.hole[i]).count();
    let both: Vec<usize> = (0..n).filter(|&i| !a.hole[i] && !b.hole[i]).collect();
    let close = both.iter().filter(|&&i| (0..4).all(|k| a.color[i * 4 + k].abs_diff(b.color[i * 4 + k]) <= 2)).count();
    (holes as f64 / n as f64, close as f64 / both.len().max(1) as f64)
}

#[test]
fn gpu_identity_warp_reproduces_the_input() {
    let Some(ctx) = gpu() else { return };
    let frame = render(30.0, "iso", DepthPrecision::Bits8, Viewport::new(160, 120));
    let mut rp = GpuReprojector::new(&ctx);
    rp.upload(&frame);
    for method in Method::ALL {
        let img = rp.reproject(&frame.camera(), method).unwrap();
        let mut wrong = 0;
        for i in 0..frame.pixel_count() {
            let ok = if frame.depth.is_hole(i) {
                img.hole[i]
            } else {
                !img.hole[i]
                    && img.color[i * 4..i * 4 + 4] == frame.color[i * 4..i * 4 + 4]
                    && (img.depth[i] as f64 - frame.window_z(i).unwrap()).abs() < 1e-5
            };
            wrong += !ok as usize;
        }
        assert_eq!(wrong, 0, "{method}: {wrong} pixels differ from the input");
    }
}

/// Also from frames the server lowered to half and a quarter of the target's size: the GPU's
/// points cover their source pixel's footprint (instanced, `vs_points`) as the CPU's do
/// (`plot_square`), under the same bounds.
#[test]
fn gpu_reprojector_matches_the_cpu_reprojector() {
    let Some(ctx) = gpu() else { return };
    let vp = Viewport::new(192, 144);
    let mut gpu_rp = GpuReprojector::new(&ctx);
    let mut cpu_rp = Reprojector::new();
    let cases =
        [("iso", DepthPrecision::Bits8, 1), ("ramp", DepthPrecision::Bits16, 1), ("iso", DepthPrecision::Bits8, 2)];
    for (tf, precision, div) in cases.into_iter().chain([("iso", DepthPrecision::Bits8, 4)]) {
        let src = render(0.0, tf, precision, Viewport::new(192 / div, 144 / div));
        gpu_rp.upload(&src);
        for yaw in [3.0, 10.0, -25.0] {
            let truth = render(yaw, tf, precision, vp);
            for method in Method::ALL {
                let want = cpu_rp.reproject(&src, &truth.camera(), method).clone();
                let got = gpu_rp.reproject(&truth.camera(), method).unwrap();
                let (holes, close) = agreement(&want, &got);
                let keep = |i: usize| !truth.depth.is_hole(i);
                let (hc, hg) = (hole_fraction(&want.hole, keep), hole_fraction(&got.hole, keep));
                let (pc, pg) = (
                    rectified_psnr(&want.color, &want.hole, &truth.color),
                    rectified_psnr(&got.color, &got.hole, &truth.color),
                );
                let what = format!("{tf} {precision:?} 1/{div} yaw {yaw} {method}");
                println!(
                    "{what}: holes agree {holes:.4}, color close {close:.4}; holes cpu {hc:.4} gpu {hg:.4}; \
                     PSNR cpu {pc:.2} gpu {pg:.2} dB"
                );
                assert!(holes >= 0.99, "{what}: hole masks agree on {holes}");
                assert!(close >= 0.98, "{what}: colors agree on {close}");
                assert!((pc - pg).abs() < 0.5, "{what}: PSNR {pc} vs {pg}");
                // A coarse frame's points alone cover (1-pixel points left 1 − 1/div² holes:
                // 75 and 94 %; measured 5.2–5.4 % at 3°, the rest gaps of the stretch).
                if div > 1 && yaw == 3.0 {
                    assert!(hc < 0.1 && hg < 0.1, "{what}: holes cpu {hc:.4} gpu {hg:.4}");
                }
            }
        }
    }
}

/// A new frame of another size and precision replaces the textures; drawing before any upload
/// draws nothing.
#[test]
fn gpu_reprojector_follows_frame_changes() {
    let Some(ctx) = gpu() else { return };
    let mut rp = GpuReprojector::new(&ctx);
    let cam = Camera::orbit(0.8, 0.0, 0.0, 0.0, 1.0, 45.0, Viewport::new(40, 30));
    let empty = rp.reproject(&cam, Method::Points).unwrap();
    assert!(empty.hole.iter().all(|&h| h), "drew without a frame");
    for (vp, p) in [(Viewport::new(64, 48), DepthPrecision::Bits8), (Viewport::new(50, 70), DepthPrecision::Bits16)] {
        let f = render(15.0, "iso", p, vp);
        rp.upload(&f);
        let img = rp.reproject(&f.camera(), Method::Points).unwrap();
        assert_eq!((img.width, img.height), (vp.width(), vp.height()));
        let drawn = img.hole.iter().filter(|&&h| !h).count();
        let covered = (0..f.pixel_count()).filter(|&i| !f.depth.is_hole(i)).count();
        assert_eq!(drawn, covered, "{vp:?} {p:?}");
    }
}

/// The latency levers on the GPU, against the CPU reprojector under the tolerances above: a fill
/// frame in slot 1 (two frames, one depth test, the newest winning ties) and deferred shading
/// (unlit frames with normals, lit per vertex for the target eye), each alone and together.
#[test]
fn gpu_two_frame_fill_and_deferred_shading_match_the_cpu() {
    let Some(ctx) = gpu() else { return };
    let vp = Viewport::new(192, 144);
    let vol = builtin::marschner_lobb(48);
    let tf = TransferFunction::from_spec("iso").unwrap();
    let frame = |yaw: f64, lighting| {
        let settings = RenderSettings {
            heuristic: DepthHeuristic::Entry,
            shading: Some(Default::default()),
            lighting,
            ..RenderSettings::default()
        };
        let cam = Camera::orbit(vol.bounding_radius(), yaw, 20.0, 0.0, 0.8, 45.0, vp);
        Reference::new(&vol, &settings.lut(&tf), &settings).render(&cam).frame
    };
    let target = Camera::orbit(vol.bounding_radius(), 6.0, 20.0, 0.0, 0.8, 45.0, vp);
    let (mut gpu_rp, mut cpu_rp) = (GpuReprojector::new(&ctx), Reprojector::new());
    for lighting in [render_backend::Lighting::Server, render_backend::Lighting::Display] {
        let (newest, older) = (frame(0.0, lighting), frame(12.0, lighting));
        assert_eq!(newest.normals.is_some(), lighting == render_backend::Lighting::Display);
        for two in [false, true] {
            gpu_rp.upload_slot(0, &newest);
            gpu_rp.upload_slot(1, &older);
            gpu_rp.set_active(1 + two as usize);
            let frames: Vec<&Frame25D> = if two { vec![&newest, &older] } else { vec![&newest] };
            for method in Method::ALL {
                let want = cpu_rp.reproject_all(&frames, &target, method).clone();
                let got = gpu_rp.reproject(&target, method).unwrap();
                let (holes, close) = agreement(&want, &got);
                assert!(
                    holes >= 0.99 && close >= 0.98,
                    "{lighting:?} two {two} {method}: holes {holes:.4}, color {close:.4}"
                );
            }
        }
        // The fill frame changes the image: what the newest alone leaves open, it covers.
        gpu_rp.set_active(1);
        let one = gpu_rp.reproject(&target, Method::Mesh).unwrap().hole_count();
        gpu_rp.set_active(2);
        let two = gpu_rp.reproject(&target, Method::Mesh).unwrap().hole_count();
        assert!(two < one, "{lighting:?}: holes {one} with one frame, {two} with two");
    }
}

/// A layered frame on the GPU: each layer into its own plane, then the per-pixel composite by
/// depth, against the CPU's layered warp under the same tolerances (hole masks on ≥ 99 %, color
/// within 2/255 on ≥ 98 % of pixels both drew). The GPU composites in float, the CPU in 8 bits:
/// at most one step per layer apart, inside the 2/255 for 2 layers. A one-layer upload after a
/// layered one draws one layer again.
#[test]
fn gpu_reprojector_warps_layered_frames_as_the_cpu_does() {
    let Some(ctx) = gpu() else { return };
    let vp = Viewport::new(160, 120);
    let vol = std::sync::Arc::new(builtin::marschner_lobb(48));
    let tf = TransferFunction::from_spec("translucent").unwrap();
    let settings = RenderSettings { layers: render_backend::LayerCount::Fixed(2), ..RenderSettings::default() };
    let cam = |yaw: f64| Camera::orbit(vol.bounding_radius(), yaw, 20.0, 0.0, 0.8, 45.0, vp);
    let r = render_backend::Renderer::new(vol.clone(), &tf, settings, render_backend::BackendKind::Reference).unwrap();
    let src = r.render(&cam(0.0)).unwrap().frame;
    assert_eq!(src.layers.len(), 2);
    let mut gpu_rp = GpuReprojector::new(&ctx);
    let mut cpu_rp = Reprojector::new();
    gpu_rp.upload(&src);
    for yaw in [0.0, 5.0, -12.0] {
        for method in Method::ALL {
            let want = cpu_rp.reproject(&src, &cam(yaw), method).clone();
            let got = gpu_rp.reproject(&cam(yaw), method).unwrap();
            let (holes, close) = agreement(&want, &got);
            assert!(holes >= 0.99 && close >= 0.98, "{method} {yaw}°: holes agree {holes:.4}, colors {close:.4}");
        }
    }
    // And the composite differs from warping the composite as one layer: the planes were used.
    let mut one = src.clone();
    one.layers.clear();
    gpu_rp.upload(&one);
    let flat = gpu_rp.reproject(&cam(-12.0), Method::Mesh).unwrap();
    let want_flat = cpu_rp.reproject(&one, &cam(-12.0), Method::Mesh).clone();
    let (_, close_flat) = agreement(&want_flat, &flat);
    assert!(close_flat >= 0.98, "one layer again: colors agree on {close_flat:.4}");
    let layered = cpu_rp.reproject(&src, &cam(-12.0), Method::Mesh).clone();
    let (_, same) = agreement(&layered, &flat);
    assert!(same < 0.98, "the layered and one-layer warps should differ, agree on {same:.4}");
}

/// The slope test on the GPU (`vs_mesh`'s `sloped`) as on the CPU: on `SlopedFloor`, the GPU
/// keeps the grazing floor whole and still cuts the wall's top edge, under the same bounds as
/// `reprojector.rs`'s test, and its hole mask agrees with the CPU's (the tolerance above).
#[test]
fn gpu_mesh_keeps_sloped_surfaces_as_the_cpu_does() {
    let Some(ctx) = gpu() else { return };
    let scene = voxwarp_tests::SlopedFloor::new();
    let mut gpu_rp = GpuReprojector::new(&ctx);
    let mut cpu_rp = Reprojector::new();
    gpu_rp.upload(&scene.frame);
    for slopes in [false, true] {
        (gpu_rp.slopes, cpu_rp.slopes) = (slopes, slopes);
        let want = cpu_rp.reproject(&scene.frame, &scene.target, Method::Mesh).clone();
        let got = gpu_rp.reproject(&scene.target, Method::Mesh).unwrap();
        let (agree, _) = agreement(&want, &got);
        let ((cpu, cpu_dis), (gpu, gpu_dis)) = (scene.holes(&want.hole), scene.holes(&got.hole));
        println!("slopes {slopes}: hole masks agree {agree:.4}; interior holes cpu {cpu:.4} gpu {gpu:.4}; disoccluded cpu {cpu_dis:.4} gpu {gpu_dis:.4}");
        assert!(agree >= 0.99, "slopes {slopes}: hole masks agree on {agree}");
        if slopes {
            assert!(gpu <= 0.001, "with slopes the floor is whole on the GPU ({gpu:.4})");
            assert!(gpu_dis >= 0.95, "the wall's edge is still cut on the GPU ({gpu_dis:.4})");
        } else {
            assert!(gpu >= 0.3, "the plain test cracks the floor on the GPU ({gpu:.4})");
        }
    }
}

/// A frame denser than the target (`demo --frame-scale`) on the GPU as on the CPU: points mark
/// only the target pixels whose centres lie in their square (`warp::point_reach`, `vs_points`),
/// so on the ray-traced sphere warped 2° the hole masks agree (the tolerance above), and the
/// GPU narrows the silhouette ring under `reprojector.rs`'s bounds.
#[test]
fn gpu_warps_a_denser_frame_as_the_cpu_does() {
    let Some(ctx) = gpu() else { return };
    let mut gpu_rp = GpuReprojector::new(&ctx);
    let mut cpu_rp = Reprojector::new();
    let mut plain = (0, 0);
    for scale in [1.0, 1.5] {
        let scene = voxwarp_tests::Silhouette::new(2.0, (160, 120), scale);
        gpu_rp.upload(&scene.frame);
        for method in Method::ALL {
            let want = cpu_rp.reproject(&scene.frame, &scene.target, method).clone();
            let got = gpu_rp.reproject(&scene.target, method).unwrap();
            let (agree, close) = agreement(&want, &got);
            let (cpu, gpu) = (scene.mismatch(&want.hole), scene.mismatch(&got.hole));
            println!("scale {scale} {method}: masks agree {agree:.4}, colors {close:.4}; missed, outside: cpu {cpu:?} gpu {gpu:?}");
            assert!(agree >= 0.99 && close >= 0.98, "scale {scale} {method}: masks {agree}, colors {close}");
            if method == Method::Mesh && scale == 1.0 {
                plain = gpu;
            } else if method == Method::Mesh {
                let ok = gpu.0 < plain.0 && 20 * (gpu.0 + gpu.1) <= 17 * (plain.0 + plain.1);
                assert!(ok, "missed, outside: {gpu:?} at 1.5× against {plain:?} at 1×");
            }
        }
    }
}
