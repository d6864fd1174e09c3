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
/// at least 27 dB (measured 29.7 dB; what is left is the warp's resampling and the silhouette),
/// and at least 8 dB better than the same frame lit at the server and warped (measured 19.7 dB:
/// the diffuse falloff and the highlight stay where the server's eye put them). At the frame's
/// own pose, deferred lighting reproduces the reference to at least 40 dB (measured 53.6 dB:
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

/// Colors within 2/255 but for 0.1 % of pixels, and never past `max_diff`; normals (where both
/// have one) within 0.5° and 3/255 of length but for `frac` of them, and never 5° apart; the
/// same pixels with and without a normal but for 0.1 %.
fn same_deferred(want: &Frame25D, got: &Frame25D, max_diff: i32, frac: f64) {
    let (wn, gn) = (want.normals.as_ref().unwrap(), got.normals.as_ref().unwrap());
    let (mut compared, mut off, mut worst, mut mismatch) = (0usize, 0usize, 0.0f32, 0usize);
    let (mut far, mut max) = (0usize, 0i32);
    for i in 0..want.pixel_count() {
        let d = (0..4).map(|k| (want.color[i * 4 + k] as i32 - got.color[i * 4 + k] as i32).abs()).max().unwrap();
        (far, max) = (far + (d > 2) as usize, max.max(d));
        match (reprojection::shading::decode_normal(wn.oct[i]), reprojection::shading::decode_normal(gn.oct[i])) {
            (Some(a), Some(b)) => {
                compared += 1;
                let deg = a.angle_between(b).to_degrees();
                worst = worst.max(deg);
                off += (deg > 0.5 || (a.length() - b.length()).abs() > 3.0 / 255.0) as usize;
            }
            (None, None) => {}
            _ => mismatch += 1,
        }
    }
    eprintln!("{compared} normals: {off} over 0.5°, worst {worst:.2}°, {mismatch} with one side only; colors: {far} over 2/255, worst {max}");
    assert!(max <= max_diff && far * 1000 <= want.pixel_count(), "colors: {far} pixels over 2/255, worst {max}");
    assert!(compared > 1000, "{compared} normals compared");
    assert!(mismatch * 1000 <= want.pixel_count(), "{mismatch} pixels have a normal on one side only");
    assert!((off as f64) <= frac * compared as f64 && worst < 5.0, "{off} of {compared} over 0.5°, worst {worst:.2}°");
}

/// The wgpu ray caster defers as the reference does (nearest: texel loads, no filtering unit,
/// so only f32 rounding differs, but that can move a ray's sample count by one at a grazing
/// fold: measured one pixel off by 5/255, bounded at 16), under `same_deferred`'s bounds with 1 % of
/// normals allowed past 0.5°; and its frames light at the display like the reference's (PSNR ≥ 45 dB between
/// the two lit at a target 8° away).
#[test]
fn the_gpu_backend_defers_as_the_reference_does() {
    let Some(ctx) = voxwarp_tests::gpu() else { return };
    let vol = Arc::new(builtin::marschner_lobb(48));
    let tf = TransferFunction::from_spec("iso").unwrap();
    let s = RenderSettings { interp: render_backend::Interp::Nearest, ..settings(Lighting::Display) };
    let cam = camera(30.0);
    let want = Reference::new(&vol, &s.lut(&tf), &s).render(&cam).frame;
    let gpu = render_backend::gpu::GpuRenderer::new(&ctx, vol.clone(), &tf, s.clone(), Default::default()).unwrap();
    let got = gpu.render(&cam).unwrap().frame;
    same_deferred(&want, &got, 16, 0.01);
    let mut rp = Reprojector::new();
    let target = camera(38.0);
    let a = rp.reproject(&want, &target, Method::Mesh).clone();
    let b = rp.reproject(&got, &target, Method::Mesh).clone();
    let both: Vec<bool> = (0..a.hole.len()).map(|i| a.hole[i] || b.hole[i]).collect();
    let p = rectified_psnr(&b.color, &both, &a.color);
    assert!(p >= 45.0, "lit at the display: {p:.1} dB between the backends' frames");
}

/// The SIMD packet kernel composites the same unlit color and normals as the scalar reference,
/// under `same_deferred`'s bounds (f32 in another order; where the sample grid straddles a sharp
/// fold, one sample more or less moves the weighted normal: 1 % of normals may pass 0.5°).
#[test]
fn the_packet_kernel_defers_as_the_reference_does() {
    let vol = Arc::new(builtin::marschner_lobb(48));
    let tf = TransferFunction::from_spec("iso").unwrap();
    let s = settings(Lighting::Display);
    let cam = camera(30.0);
    let want = Reference::new(&vol, &s.lut(&tf), &s).render(&cam).frame;
    let cpu = CpuRenderer::new(vol.clone(), &tf, s.clone(), CpuConfig::default()).unwrap();
    let got = cpu.render(&cam).frame;
    same_deferred(&want, &got, 2, 0.01);
}
