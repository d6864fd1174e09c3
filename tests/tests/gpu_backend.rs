//! The wgpu compute ray caster against the scalar reference (vello-style: the same cases as the
//! SIMD paths, with this backend's own tolerances).
//!
//! Tolerances, and why trilinear ones are looser than the SIMD paths' 2/255:
//! - **nearest** reads texels with `textureLoad`: no filtering hardware is involved, so the only
//!   differences are f32 rounding, as for SIMD. Same bounds: max channel diff ≤ 2/255, PSNR ≥ 50 dB,
//!   depth code within ±1 on ≥ 99.9 % of pixels. (Measured on lavapipe: max diff 1, all codes agree.)
//! - **trilinear** goes through the texture unit, which Vulkan lets compute blend weights in fixed
//!   point with as few as 8 fractional bits (llvmpipe does; so do many GPUs). A sample is then off
//!   by up to ~1/512 of its neighbours' difference. Color barely notices (PSNR ≥ 40 dB; ≥ 98.5 % of
//!   pixels within 2/255, ≥ 85 % when shaded, because central-difference gradients difference two
//!   such samples). Depth notices more: "non-transparent" is literally α > 0, and peak, gradient and
//!   MIP are arg-maxes, so a weight rounded to 0 or a near-tie moves the chosen sample by a step or
//!   jumps along a flat stretch. Bounds: hole masks agree on ≥ 99.5 % of pixels, and the depth point
//!   lies within one sample step plus one quantization step of the reference's, in object space,
//!   on ≥ 90 % of pixels with depth. (Measured worst cases on lavapipe: PSNR 40.9 dB, 88.6 % within
//!   2/255 shaded, 98.7 % unshaded; holes 99.7 %; depth 91.7 %, the gradient heuristic.)

use render_backend::gpu::{GpuConfig, GpuRenderer};
use render_backend::raycast::Reference;
use render_backend::{io, Interp, RenderSettings, Shading, TransferFunction};
use reprojection::metrics::psnr_masked;
use reprojection::warp::unproject_pixel;
use reprojection::{Camera, DepthHeuristic, Frame25D, Viewport};
use std::sync::Arc;
use voxwarp_tests::gpu;

struct Bounds {
    max_diff: Option<u8>,
    min_psnr: f64,
    /// Share of pixels within 2/255, unshaded and shaded.
    min_close: (f64, f64),
    min_holes_agree: f64,
    /// Share of pixels whose code is within ±1 (`exact_depth`) or whose depth point is within a
    /// sample step plus a quantization step.
    min_depth: f64,
    exact_depth: bool,
}

const NEAREST: Bounds = Bounds {
    max_diff: Some(2),
    min_psnr: 50.0,
    min_close: (1.0, 1.0),
    min_holes_agree: 0.999,
    min_depth: 0.999,
    exact_depth: true,
};
const TRILINEAR: Bounds = Bounds {
    max_diff: None,
    min_psnr: 40.0,
    min_close: (0.985, 0.85),
    min_holes_agree: 0.995,
    min_depth: 0.90,
    exact_depth: false,
};

#[derive(Debug, Clone, Copy)]
struct Compare {
    max_diff: u8,
    psnr: f64,
    close: f64,
    /// Same hole mask and code within ±1.
    depth_agree: f64,
    /// Same hole mask.
    holes_agree: f64,
    /// Depth points within one sample step plus one quantization step, in object space.
    within_step: f64,
}

/// Object-space distance of two frames' depth points at pixel `i`, and the distance one
/// quantization step makes there in `a`.
fn depth_gap(a: &Frame25D, b: &Frame25D, i: usize) -> Option<(f64, f64)> {
    let (col, row) = ((i % a.width as usize) as u32, (i / a.width as usize) as u32);
    let (pa, pb) = (unproject_pixel(a, col, row)?, unproject_pixel(b, col, row)?);
    let mut a1 = a.clone();
    let q = a.depth.code(i);
    a1.depth.set_code(i, if q < a.depth.precision().max_code() as u16 { q + 1 } else { q - 1 });
    let quant = unproject_pixel(&a1, col, row)?.distance(pa);
    Some((pa.distance(pb), quant))
}

fn compare(a: &Frame25D, b: &Frame25D, step: f64) -> Compare {
    let max_diff = a.color.iter().zip(&b.color).map(|(x, y)| x.abs_diff(*y)).max().unwrap();
    let psnr = psnr_masked(&a.color, &b.color, |_| true);
    let n = a.pixel_count();
    let close = (0..n).filter(|&i| (0..4).all(|k| a.color[i * 4 + k].abs_diff(b.color[i * 4 + k]) <= 2)).count();
    let agree = (0..n)
        .filter(|&i| {
            let (p, q) = (a.depth.code(i), b.depth.code(i));
            (p == 0) == (q == 0) && p.abs_diff(q) <= 1
        })
        .count();
    let covered: Vec<usize> = (0..n).filter(|&i| !a.depth.is_hole(i) && !b.depth.is_hole(i)).collect();
    let within = covered.iter().filter(|&&i| depth_gap(a, b, i).is_some_and(|(g, q)| g <= step + q + 1e-9)).count();
    let holes = (0..n).filter(|&i| a.depth.is_hole(i) == b.depth.is_hole(i)).count();
    Compare {
        holes_agree: holes as f64 / n as f64,
        within_step: within as f64 / covered.len().max(1) as f64,
        max_diff,
        psnr: if psnr.is_nan() { f64::INFINITY } else { psnr },
        close: close as f64 / n as f64,
        depth_agree: agree as f64 / n as f64,
    }
}

#[test]
fn gpu_matches_reference() {
    let Some(ctx) = gpu() else { return };
    let mut cases = voxwarp_tests::setting_cases();
    cases.push((
        "nearest shaded",
        RenderSettings {
            interp: Interp::Nearest,
            shading: Some(Shading::default()),
            heuristic: DepthHeuristic::Threshold,
            ..Default::default()
        },
    ));
    let vp = Viewport::new(61, 47); // odd sizes: partial workgroups at the edges
    let mut worst = [(0u8, f64::INFINITY, 1.0f64, 1.0f64, 1.0f64); 2];
    let mut checked = 0;
    let mut failures = Vec::new();
    for (vol, tf_name) in voxwarp_tests::reference_volumes() {
        let tf = TransferFunction::from_spec(tf_name).unwrap();
        let vol = Arc::new(vol);
        for (yaw, pitch, dist) in [(0.0, 0.0, 1.0), (37.0, 21.0, 0.8), (200.0, -65.0, 0.6)] {
            let cam = Camera::orbit(vol.bounding_radius(), yaw, pitch, 0.0, dist, 45.0, vp);
            let mut all = cases.clone();
            if yaw == 37.0 {
                for h in DepthHeuristic::ALL {
                    all.push(("heuristic", RenderSettings { heuristic: h, ..Default::default() }));
                    all.push((
                        "heuristic nearest",
                        RenderSettings { heuristic: h, interp: Interp::Nearest, ..Default::default() },
                    ));
                }
            }
            for (label, settings) in all {
                let lut = settings.lut(&tf);
                let want = Reference::new(&vol, &lut, &settings).render(&cam);
                let r = GpuRenderer::new(&ctx, vol.clone(), &tf, settings.clone(), GpuConfig::default()).unwrap();
                let got = r.render(&cam).unwrap();
                let c = compare(&want.frame, &got.frame, settings.step(&vol) as f64);
                let (b, wi) = if settings.interp == Interp::Nearest { (&NEAREST, 0) } else { (&TRILINEAR, 1) };
                let depth = if b.exact_depth { c.depth_agree } else { c.within_step };
                let w = &mut worst[wi];
                *w = (w.0.max(c.max_diff), w.1.min(c.psnr), w.2.min(c.close), w.3.min(c.holes_agree), w.4.min(depth));
                let what = format!("{} {tf_name} yaw {yaw} {label} {}: {c:?}", vol.name, settings.heuristic);
                let min_close = if settings.shading.is_some() { b.min_close.1 } else { b.min_close.0 };
                let mut bad = Vec::new();
                if b.max_diff.is_some_and(|m| c.max_diff > m) {
                    bad.push("max channel diff");
                }
                if c.psnr < b.min_psnr {
                    bad.push("PSNR");
                }
                if c.close < min_close {
                    bad.push("pixels within 2/255");
                }
                if c.holes_agree < b.min_holes_agree {
                    bad.push("hole masks");
                }
                if depth < b.min_depth {
                    bad.push("depth");
                }
                if !bad.is_empty() {
                    failures.push(format!("{what}: {}", bad.join(", ")));
                }
                assert_eq!(got.stats.covered_pixels, want.stats.covered_pixels, "{what}: coverage");
                assert_eq!(got.frame.depth_range, want.frame.depth_range, "{what}: depth range");
                checked += 1;
            }
        }
    }
    for (name, w) in ["nearest", "trilinear"].iter().zip(worst) {
        println!(
            "gpu {name}: worst channel diff {}, PSNR {:.1} dB, within 2/255 {:.4}, holes agree {:.4}, depth {:.4}",
            w.0, w.1, w.2, w.3, w.4
        );
    }
    println!("{checked} frames checked on {}", ctx.describe());
    assert!(failures.is_empty(), "{} of {checked} frames out of tolerance:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn gpu_skipping_changes_nothing_but_the_sample_count() {
    let Some(ctx) = gpu() else { return };
    let vol = Arc::new(io::load("builtin:nested-spheres:64", &Default::default()).unwrap());
    let tf = TransferFunction::from_spec("iso").unwrap();
    let cam = Camera::orbit(vol.bounding_radius(), 20.0, 10.0, 0.0, 1.0, 45.0, Viewport::new(96, 64));
    // Plain, and pre-integrated with a two-pass heuristic (the second pass jumps too), which still
    // samples the first sample of each empty cell and saves less.
    let pre = RenderSettings {
        preintegrated: true,
        step_voxels: 1.3,
        heuristic: reprojection::DepthHeuristic::RelativeThreshold,
        ..RenderSettings::default()
    };
    // And the band volume, whose empty coarse cells the skip tree jumps whole.
    let (band, band_tf) = voxwarp_tests::band_volume();
    let band = Arc::new(band);
    let band_cam = Camera::orbit(band.bounding_radius(), 20.0, 10.0, 0.0, 0.9, 45.0, Viewport::new(80, 64));
    let cases = [
        ("plain", &vol, &tf, &cam, RenderSettings::default(), 2, 1),
        ("preintegrated", &vol, &tf, &cam, pre.clone(), 4, 3),
        ("band plain", &band, &band_tf, &band_cam, RenderSettings::default(), 2, 1),
        ("band preintegrated", &band, &band_tf, &band_cam, pre, 4, 3),
    ];
    for (what, vol, tf, cam, settings, num, den) in cases {
        let render = |skip: bool| {
            let cfg = GpuConfig { empty_space_skipping: skip };
            GpuRenderer::new(&ctx, vol.clone(), tf, settings.clone(), cfg).unwrap().render(cam).unwrap()
        };
        let (base, skip) = (render(false), render(true));
        assert!(base.frame.color == skip.frame.color, "{what}: skipping changed the image");
        assert!(base.frame.depth == skip.frame.depth, "{what}: skipping changed the depth");
        assert_eq!(base.stats.covered_pixels, skip.stats.covered_pixels);
        assert!(
            skip.stats.samples * num < base.stats.samples * den,
            "{what}: {} vs {}",
            skip.stats.samples,
            base.stats.samples
        );
    }
}

/// The trilinear tolerance is about the texture unit's weight precision, not the algorithm: the
/// same volume stored as f32 and filtered in float (`R32Float`, where the adapter can) meets the
/// SIMD paths' tight bounds, while its u8 copy (`R8Unorm`, fixed-point weights) does not need to.
#[test]
fn float_filtering_meets_the_tight_bounds() {
    let Some(ctx) = gpu() else { return };
    if !ctx.has(wgpu::Features::FLOAT32_FILTERABLE) {
        println!("SKIP: {} cannot filter R32Float", ctx.describe());
        return;
    }
    let v8 = io::load("builtin:marschner-lobb:48", &Default::default()).unwrap();
    let render_backend::VoxelData::U8(d) = &v8.data else { panic!("marschner-lobb is u8") };
    // The same values as f32, with the full 0..255 range so both normalize alike.
    let mut f: Vec<f32> = d.iter().map(|&x| x as f32).collect();
    (f[0], f[1]) = (0.0, 255.0);
    let mut v8_same = d.clone();
    (v8_same[0], v8_same[1]) = (0, 255);
    let tf = TransferFunction::from_spec("ramp").unwrap();
    let s = RenderSettings::default();
    let mut psnr = Vec::new();
    for data in [render_backend::VoxelData::U8(v8_same), render_backend::VoxelData::F32(f)] {
        let vol = Arc::new(render_backend::Volume::new("test", "ml", v8.dims, v8.spacing, data).unwrap());
        let cam = Camera::orbit(vol.bounding_radius(), 37.0, 21.0, 0.0, 0.8, 45.0, Viewport::new(61, 47));
        let want = Reference::new(&vol, &s.lut(&tf), &s).render(&cam);
        let r = GpuRenderer::new(&ctx, vol.clone(), &tf, s.clone(), GpuConfig::default()).unwrap();
        let c = compare(&want.frame, &r.render(&cam).unwrap().frame, s.step(&vol) as f64);
        println!("{:?}: {c:?}", r.volume_format());
        psnr.push((r.volume_format(), c));
    }
    let (fmt, c) = psnr[1];
    assert_eq!(fmt, wgpu::TextureFormat::R32Float);
    assert!(c.max_diff <= 2 && c.psnr >= 50.0 && c.depth_agree >= 0.999, "float filtering: {c:?}");
    assert!(psnr[1].1.psnr >= psnr[0].1.psnr, "float filtering is not closer than 8-bit weights");
}

/// One renderer shared by threads (as the server's render stage may): each frame is the one its
/// own camera gives alone.
#[test]
fn concurrent_frames_do_not_mix() {
    let Some(ctx) = gpu() else { return };
    let vol = Arc::new(io::load("builtin:marschner-lobb:32", &Default::default()).unwrap());
    let tf = TransferFunction::from_spec("ramp").unwrap();
    let r = GpuRenderer::new(&ctx, vol.clone(), &tf, RenderSettings::default(), GpuConfig::default()).unwrap();
    let cams: Vec<Camera> = (0..4)
        .map(|k| Camera::orbit(vol.bounding_radius(), 40.0 * k as f64, 10.0, 0.0, 1.0, 45.0, Viewport::new(48, 40)))
        .collect();
    let alone: Vec<_> = cams.iter().map(|c| r.render(c).unwrap().frame).collect();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|k| {
                let (r, c) = (&r, &cams[k]);
                s.spawn(move || (0..3).map(|_| r.render(c).unwrap().frame).collect::<Vec<_>>())
            })
            .collect();
        for (k, h) in handles.into_iter().enumerate() {
            for f in h.join().unwrap() {
                assert_eq!(f.color, alone[k].color, "camera {k}: a frame mixed with another's");
                assert_eq!(f.depth, alone[k].depth);
            }
        }
    });
}

/// What a context shares (the ray caster's pipeline) is built once per device, whichever clone
/// asks, and one of each type.
#[test]
fn the_context_builds_each_shared_object_once() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let Some(ctx) = gpu() else { return };
    struct A(u32);
    struct B;
    let made = AtomicUsize::new(0);
    let make = |v| {
        made.fetch_add(1, Ordering::Relaxed);
        A(v)
    };
    let first = ctx.shared(|_| make(7));
    let again = ctx.clone().shared(|_| make(8));
    assert!(Arc::ptr_eq(&first, &again) && again.0 == 7, "a second A was made");
    ctx.shared(|_| {
        made.fetch_add(1, Ordering::Relaxed);
        B
    });
    assert_eq!(made.load(Ordering::Relaxed), 2, "one A and one B");
}
