//! Deferred shading (`--lighting display`): frames carry unlit color and normals, and the display
//! lights them for the eye it warps to. Judged against the reference ray caster's lit image at
//! the target pose, on a sphere (whose shading changes with every view, unlike its silhouette).

use render_backend::builtin;
use render_backend::cpu::{CpuConfig, CpuRenderer};
use render_backend::raycast::Reference;
use render_backend::{Lighting, RenderSettings, TransferFunction};
use reprojection::metrics::rectified_psnr;
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, DepthHeuristic, DepthPrecision, Frame25D, Viewport};
use std::sync::Arc;

fn settings(lighting: Lighting) -> RenderSettings {
    RenderSettings {
        shading: Some(Default::default()),
        lighting,
        heuristic: DepthHeuristic::Entry,
        depth_precision: DepthPrecision::Bits16,
        ..RenderSettings::default()
    }
}

fn camera(yaw: f64) -> Camera {
    Camera::orbit(0.866, yaw, 15.0, 0.0, 0.45, 45.0, Viewport::new(200, 150))
}

fn reference(vol: &render_backend::Volume, yaw: f64, lighting: Lighting) -> Frame25D {
    let tf = TransferFunction::from_spec("iso:0.5").unwrap();
    let s = settings(lighting);
    let lut = s.lut(&tf);
    Reference::new(vol, &lut, &s).render(&camera(yaw)).frame
}

/// Lit at the display, a sphere rendered 12° away matches the reference's lit image there to
/// at least 27 dB (measured 29.8 dB; what is left is the warp's resampling and the silhouette),
/// and at least 8 dB better than the same frame lit at the server and warped (measured 19.7 dB:
/// the diffuse falloff and the highlight stay where the server's eye put them). At the frame's
/// own pose, deferred lighting reproduces the reference to at least 40 dB (measured 51.9 dB:
/// one opacity-weighted normal per pixel against per-sample normals, and 8-bit rounding).
#[test]
fn a_sphere_lit_at_the_display_matches_the_reference_far_better_than_lit_at_server() {
    let vol = builtin::sphere(64);
    let (from, to) = (0.0, 12.0);
    let truth = reference(&vol, to, Lighting::Server);
    let deferred = reference(&vol, from, Lighting::Display);
    let lit = reference(&vol, from, Lighting::Server);
    let normals = deferred.normals.as_ref().expect("a deferred frame carries normals");
    let with_depth = (0..deferred.pixel_count()).filter(|&i| !deferred.depth.is_hole(i)).count();
    let with_normal = normals.oct.iter().filter(|&&c| c != 0).count();
    assert!(with_depth > 5000 && with_normal * 10 >= with_depth * 9, "{with_normal} normals, {with_depth} depths");
    assert!(lit.normals.is_none());
    let mut rp = Reprojector::new();
    let own = rp.reproject(&deferred, &deferred.camera(), Method::Points);
    let at_own = rectified_psnr(&own.color, &own.hole, &lit.color);
    let target = camera(to);
    let shown = rp.reproject(&deferred, &target, Method::Mesh);
    let p_display = rectified_psnr(&shown.color, &shown.hole, &truth.color);
    let shown = rp.reproject(&lit, &target, Method::Mesh);
    let p_server = rectified_psnr(&shown.color, &shown.hole, &truth.color);
    eprintln!("own pose {at_own:.1} dB; after 12°: display {p_display:.1} dB, server {p_server:.1} dB");
    assert!(at_own >= 40.0, "at its own pose: {at_own:.1} dB");
    assert!(p_display >= 27.0, "lit at the display: {p_display:.1} dB");
    assert!(p_display >= p_server + 8.0, "display {p_display:.1} dB against server {p_server:.1} dB");
}

/// The SIMD packet kernel composites the same unlit color and normals as the scalar reference:
/// colors within 2 of 255 (f32 in another order); normals within 0.5° but for at most 1 % of
/// pixels (where the sample grid straddles a sharp fold, one sample more or less moves the
/// weighted normal), and never by 3°.
#[test]
fn the_packet_kernel_defers_as_the_reference_does() {
    let vol = Arc::new(builtin::marschner_lobb(48));
    let tf = TransferFunction::from_spec("iso").unwrap();
    let s = settings(Lighting::Display);
    let cam = camera(30.0);
    let want = Reference::new(&vol, &s.lut(&tf), &s).render(&cam).frame;
    let cpu = CpuRenderer::new(vol.clone(), &tf, s.clone(), CpuConfig::default()).unwrap();
    let got = cpu.render(&cam).frame;
    let (wn, gn) = (want.normals.clone().unwrap(), got.normals.clone().unwrap());
    let (mut compared, mut off, mut worst) = (0, 0, 0.0f32);
    for i in 0..want.pixel_count() {
        for k in 0..4 {
            let (a, b) = (want.color[i * 4 + k] as i32, got.color[i * 4 + k] as i32);
            assert!((a - b).abs() <= 2, "pixel {i} channel {k}: {a} vs {b}");
        }
        let (a, b) = (reprojection::shading::decode_normal(wn.oct[i]), reprojection::shading::decode_normal(gn.oct[i]));
        if let (Some(a), Some(b)) = (a, b) {
            compared += 1;
            let deg = a.angle_between(b).to_degrees();
            worst = worst.max(deg);
            off += (deg > 0.5) as usize;
        } else {
            assert_eq!(a.is_some(), b.is_some(), "pixel {i}");
        }
    }
    eprintln!("{compared} normals: {off} over 0.5°, worst {worst:.2}°");
    assert!(compared > 1000, "{compared} normals compared");
    assert!(off * 100 <= compared && worst < 3.0, "{off} of {compared} over 0.5°, worst {worst:.2}°");
}
