//! Multi-layer frames (issue 15): the layered warp against the ground truth, `--layers auto`,
//! and layered frames on the wire.

use net::wire::{ColorCodec, DepthCodec, EyeView, FramePairHeader, Kind, Message, RenderRequest};
use render_backend::tf::ControlPoint;
use render_backend::{builtin, BackendKind, LayerCount, RenderSettings, Renderer, TransferFunction, Volume, VoxelData};
use reprojection::metrics::rectified_psnr;
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, DepthHeuristic, Eye, Frame25D, LayerError, Viewport};
use std::sync::Arc;

/// Two translucent slabs across the view axis, 30 voxels apart, their densities waves of 16
/// voxels, across x in front and across y behind: any turn slides one over the other by
/// parallax. Smooth, so resampling alone costs little.
fn two_slabs() -> Volume {
    let n = 64;
    let mut v = vec![0u8; n * n * n];
    let wave = |u: usize| 0.5 - 0.5 * (u as f64 * std::f64::consts::TAU / 16.0).cos();
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let d = if (14..20).contains(&z) {
                    wave(x)
                } else if (44..50).contains(&z) {
                    wave(y)
                } else {
                    0.0
                };
                v[(z * n + y) * n + x] = (255.0 * d).round() as u8;
            }
        }
    }
    Volume::new("two-slabs", "two-slabs", [n; 3], [1.0; 3], VoxelData::U8(v)).unwrap()
}

/// White, opacity up to 0.15 per voxel with the value: up to 0.6 per slab.
fn white_tf() -> TransferFunction {
    let p = |x: f32, a: f32| ControlPoint { x, rgba: [1.0, 1.0, 1.0, a] };
    TransferFunction::new("white", vec![p(0.0, 0.0), p(1.0, 0.15)]).unwrap()
}

fn camera(vol: &Volume, yaw: f64) -> Camera {
    Camera::orbit(vol.bounding_radius(), yaw, 0.0, 0.0, 0.9, 45.0, Viewport::new(192, 192))
}

/// A layered frame of two slabs warped 8° reprojects to within 32 dB of the ground truth
/// (mesh, rectified PSNR), while the best of all eight depth heuristics with one layer stays
/// under 31: one depth per pixel can put each wave at only one of the two depths. Measured:
/// 34.1 and 29.8 dB; the bounds split the gap.
#[test]
fn two_translucent_slabs_need_two_layers() {
    let vol = Arc::new(two_slabs());
    let tf = white_tf();
    let settings = RenderSettings { step_voxels: 0.5, ..RenderSettings::default() };
    let r = Renderer::new(vol.clone(), &tf, settings.clone(), BackendKind::Reference).unwrap();
    let truth = r.render(&camera(&vol, 8.0)).unwrap().frame;
    let mut rp = Reprojector::new();
    let psnr = |rp: &mut Reprojector, f: &Frame25D| {
        let img = rp.reproject(f, &truth.camera(), Method::Mesh);
        rectified_psnr(&img.color, &img.hole, &truth.color)
    };
    let best_one = DepthHeuristic::ALL
        .iter()
        .map(|&h| {
            let f = r.render_with(&camera(&vol, 0.0), &RenderSettings { heuristic: h, ..settings.clone() }).unwrap();
            (psnr(&mut rp, &f.frame), h)
        })
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .unwrap();
    let two = RenderSettings { layers: LayerCount::Fixed(2), ..settings.clone() };
    let layered = r.render_with(&camera(&vol, 0.0), &two).unwrap().frame;
    assert_eq!(layered.layers.len(), 2);
    layered.check_layers().unwrap();
    let p2 = psnr(&mut rp, &layered);
    eprintln!("two slabs at 8°: 2 layers {p2:.2} dB, 1 layer at best {:.2} dB ({})", best_one.0, best_one.1);
    assert!(p2 >= 32.0, "two layers: {p2:.2} dB");
    assert!(best_one.0 < 31.0, "one layer ({}): {:.2} dB", best_one.1, best_one.0);
}

/// At an unchanged pose the layered warp gives back the ray's composite, up to the 8-bit
/// rounding of k layers composited again (at most 1 per layer and channel).
#[test]
fn a_layered_frame_warped_to_its_own_pose_is_its_composite() {
    let vol = Arc::new(builtin::nested_spheres(48));
    let tf = TransferFunction::from_spec("translucent").unwrap();
    let cam = Camera::orbit(vol.bounding_radius(), 30.0, 15.0, 0.0, 0.8, 45.0, Viewport::new(96, 64));
    for k in [2u8, 4] {
        let settings = RenderSettings { layers: LayerCount::Fixed(k), ..RenderSettings::default() };
        let f = Renderer::new(vol.clone(), &tf, settings, BackendKind::Reference).unwrap().render(&cam).unwrap().frame;
        let img = Reprojector::new().reproject(&f, &cam, Method::Points).clone();
        let worst = img.color.iter().zip(&f.color).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
        assert!(worst <= k as i32, "{k} layers: a channel off by {worst}");
        let layered_px = (0..f.pixel_count()).filter(|&i| f.layers[1].front.code(i) != 0).count();
        assert!(layered_px > f.pixel_count() / 10, "{k} layers: only {layered_px} pixels have a second segment");
    }
}

/// `--layers auto` keeps one layer for an opaque iso TF and more for a translucent one, on each
/// builtin that has both kinds of material, and says why, on the scalar tracer and on the SIMD
/// packets.
#[test]
fn auto_layers_follow_the_transfer_function() {
    for spec in ["marschner-lobb", "nested-spheres", "sphere"] {
        let vol = Arc::new(builtin::from_spec(spec).unwrap());
        let cam = Camera::orbit(vol.bounding_radius(), 30.0, 15.0, 0.0, 0.8, 45.0, Viewport::new(96, 64));
        let settings = RenderSettings { layers: LayerCount::Auto, ..RenderSettings::default() };
        for ((tf, want_many), backend) in [("iso", false), ("translucent", true)]
            .into_iter()
            .flat_map(|c| [(c, BackendKind::Reference), (c, BackendKind::Cpu(Default::default()))])
        {
            let tf = TransferFunction::from_spec(tf).unwrap();
            let out = Renderer::new(vol.clone(), &tf, settings.clone(), backend).unwrap().render(&cam).unwrap();
            let c = out.layer_choice.expect("auto reports its choice");
            assert_eq!(c.layers as usize, out.frame.layers.len().max(1), "{spec} {}", tf.name);
            assert_eq!(c.layers > 1, want_many, "{spec} {}: {}", tf.name, c.why);
            assert!(c.why.starts_with(&format!("{} layer", c.layers)), "{}", c.why);
            out.frame.check_layers().unwrap();
        }
    }
}

fn request(f: &Frame25D) -> RenderRequest {
    RenderRequest {
        timestamp_ns: 7,
        request: 7,
        eyes: vec![EyeView { eye: Eye::Mono, view: f.view, proj: f.proj, viewport: f.viewport }],
        heuristic: DepthHeuristic::RelativeThreshold,
        lighting: Default::default(),
        acked: Vec::new(),
        step: None,
    }
}

fn layered_frame(dist: f64) -> Frame25D {
    let vol = Arc::new(builtin::nested_spheres(32));
    let tf = TransferFunction::from_spec("translucent").unwrap();
    let cam = Camera::orbit(vol.bounding_radius(), 30.0, 15.0, 0.0, dist, 45.0, Viewport::new(80, 60));
    let settings = RenderSettings { layers: LayerCount::Fixed(3), ..RenderSettings::default() };
    Renderer::new(vol, &tf, settings, BackendKind::Reference).unwrap().render(&cam).unwrap().frame
}

/// Layers travel losslessly through the codecs and the crop; a one-layer frame's header has no
/// layer entry at all, so it costs what it did before layers.
#[test]
fn layered_frames_cross_the_wire_exactly() {
    for dist in [0.6, 2.5] {
        let f = layered_frame(dist);
        let m = net::server::encode_frame_pair(
            &request(&f),
            0,
            &[(f.clone(), 1.0)],
            ColorCodec::Snappy,
            DepthCodec::PredictSnappy,
        );
        let h: FramePairHeader = m.decode().unwrap();
        assert!(dist < 1.0 || h.eyes[0].crop.is_some(), "a far view is cropped");
        let back = net::client::decode_pair(&m).unwrap();
        assert_eq!(back.eyes[0].layers, f.layers, "at {dist}");
        assert_eq!(back.eyes[0].color, f.color);
    }
    let mut one = layered_frame(0.6);
    one.layers.clear();
    let m = net::server::encode_frame_pair(
        &request(&one),
        0,
        &[(one.clone(), 1.0)],
        ColorCodec::Snappy,
        DepthCodec::PredictSnappy,
    );
    assert!(!String::from_utf8_lossy(&m.header).contains("layers"));
}

/// A layer count over the cap is refused before anything is decoded, and a segment whose back
/// lies before its front (or before the previous segment's back) is refused by name.
#[test]
fn malformed_layered_frames_are_refused_with_a_reason() {
    let f = layered_frame(0.6);
    let m = net::server::encode_frame_pair(
        &request(&f),
        0,
        &[(f.clone(), 1.0)],
        ColorCodec::Snappy,
        DepthCodec::PredictSnappy,
    );
    let mut h: FramePairHeader = m.decode().unwrap();
    let l = h.eyes[0].layers[0];
    h.eyes[0].layers = vec![l; 9];
    let e = net::client::decode_pair(&Message::new(Kind::FramePair, &h, m.blobs.clone())).unwrap_err().to_string();
    assert!(e.contains("9 layers, more than the cap of 8"), "{e}");

    let i = (0..f.pixel_count())
        .find(|&i| f.layers[0].back.code(i) > 2 && f.layers[1].front.code(i) > 2)
        .expect("a pixel with two segments");
    let mut bad = f.clone();
    let front = bad.layers[1].front.code(i);
    bad.layers[1].back.set_code(i, front - 1);
    assert!(matches!(bad.check_layers(), Err(LayerError::BackBeforeFront { layer: 1, .. })));
    let m =
        net::server::encode_frame_pair(&request(&bad), 0, &[(bad, 1.0)], ColorCodec::Snappy, DepthCodec::PredictSnappy);
    let e = net::client::decode_pair(&m).unwrap_err().to_string();
    assert!(e.contains("layer 1") && e.contains("ends") && e.contains("before it starts"), "{e}");

    let mut bad = f.clone();
    let prev_back = bad.layers[0].back.code(i);
    bad.layers[1].front.set_code(i, prev_back - 1);
    assert!(matches!(bad.check_layers(), Err(LayerError::Overlap { layer: 1, .. })), "{:?}", bad.check_layers());
}

/// The SIMD packets and the GPU kernel cut layers as the scalar tracer does (vello-style: one
/// body, one test per SIMD path and one for the GPU, each with its tolerances). Both cut at the
/// same slabs (the reference probe's), so what is compared is the cut itself. A pixel agrees
/// where both frames have the segment with its ends within ±1, or neither has it: a
/// contribution whose eye depth lies within rounding of a slab bound moves to the next slab, and
/// moves both slabs' ends. The probes' cumulative histograms agree within a share of their mass:
/// a contribution within rounding of a bin edge lands in the next bin.
struct LayerBounds {
    /// Cumulative probe histograms' largest difference, as a share of the mass.
    probe: f64,
    /// Per layer, and for the composite.
    min_psnr: f64,
    /// Pixels that agree on whether a layer has a segment there.
    min_present: f64,
    /// Pixels where the segment's ends agree, or not both have one.
    min_ends: f64,
    /// Ends agree within ±1 code (false), or within one sample step plus one code in object
    /// space (true).
    ends_within_step: bool,
    /// Whether the two probes must place the same slabs.
    same_slabs: bool,
}

/// The one-layer frame's bounds (`cpu_backend.rs`: PSNR ≥ 50 dB, codes within ±1 on ≥ 99.9 % of
/// the pixels), per layer; the probes within 1e-4 of the mass (measured: at most 4.5e-6 on these
/// scenes; a probe that bins one step off moves whole bins' mass). The GPU's nearest reads texels
/// (`gpu_backend.rs`: only f32 rounding differs), and its probe sums in fixed point (2^-25 per
/// contribution), so the same bounds hold.
const EXACT: LayerBounds = LayerBounds {
    probe: 1e-4,
    min_psnr: 50.0,
    min_present: 0.999,
    min_ends: 0.999,
    ends_within_step: false,
    same_slabs: true,
};
/// The GPU's trilinear goes through the texture unit's fixed-point weights, and gets the
/// one-layer GPU frame's bounds (`gpu_backend.rs`): PSNR ≥ 40 dB, hole masks (here: presence)
/// agree on ≥ 99.5 %, depth points within a sample step plus a code on ≥ 90 % of the pixels. A segment's ends
/// are its first and last samples with α > 0, arg-mins and arg-maxes as the entry and exit
/// heuristics are, which a weight rounded to 0 moves along a faint stretch. The probes' mass moves
/// with those samples (bound 1e-3), which can move a bound by a bin: the slabs may differ, and both
/// frames are cut at the reference's. The nearest cases check the cut itself exactly.
const GPU_TRILINEAR: LayerBounds = LayerBounds {
    probe: 1e-3,
    min_psnr: 40.0,
    min_present: 0.995,
    min_ends: 0.90,
    ends_within_step: true,
    same_slabs: false,
};

/// Whether two layers' segment ends at pixel `i` agree: within ±1 code, or (`step`: Some) their
/// points within a sample step plus one code in object space. `fa`, `fb`: frames whose depth
/// planes are the two ends (`fa` is changed and restored).
fn ends_agree(fa: &mut Frame25D, fb: &Frame25D, i: usize, step: Option<f64>) -> bool {
    use reprojection::warp::unproject_pixel;
    let q = fa.depth.code(i);
    let Some(step) = step else { return q.abs_diff(fb.depth.code(i)) <= 1 };
    let (col, row) = ((i % fa.width as usize) as u32, (i / fa.width as usize) as u32);
    let (Some(pa), Some(pb)) = (unproject_pixel(fa, col, row), unproject_pixel(fb, col, row)) else { return false };
    fa.depth.set_code(i, if q < fa.depth.precision().max_code() as u16 { q + 1 } else { q - 1 });
    let code = unproject_pixel(fa, col, row).map_or(f64::INFINITY, |p| p.distance(pa));
    fa.depth.set_code(i, q);
    pa.distance(pb) <= step + code + 1e-9
}

/// What cuts the layered frames under test.
#[derive(Clone, Copy)]
enum Caster {
    Simd(render_backend::cpu::SimdPath),
    Gpu,
}

fn layers_match_the_reference(caster: Caster) {
    use render_backend::cpu::{CpuConfig, CpuRenderer};
    use render_backend::gpu::{GpuConfig, GpuRenderer};
    use render_backend::raycast::layers::{Cut, DepthAxis, ProbeBins, Slabs, MIN_APART_VOXELS};
    use render_backend::raycast::{Interp, Reference, Shading};
    let ctx = match caster {
        Caster::Simd(path) if !path.supported() => {
            println!("SKIP {}: this CPU lacks it", path.name());
            return;
        }
        Caster::Simd(_) => None,
        Caster::Gpu => match voxwarp_tests::gpu() {
            Some(ctx) => Some(ctx),
            None => return,
        },
    };
    let name = match caster {
        Caster::Simd(path) => path.name().to_string(),
        Caster::Gpu => "gpu".into(),
    };
    let scenes: Vec<(Volume, TransferFunction)> = vec![
        (builtin::nested_spheres(48), TransferFunction::from_spec("translucent").unwrap()),
        (builtin::from_spec("marschner-lobb:48").unwrap(), TransferFunction::from_spec("translucent").unwrap()),
        (two_slabs(), white_tf()),
    ];
    let mut cases = vec![
        ("plain", RenderSettings::default()),
        (
            "shaded 16-bit",
            RenderSettings {
                shading: Some(Shading::default()),
                depth_precision: reprojection::DepthPrecision::Bits16,
                ..Default::default()
            },
        ),
        ("preintegrated", RenderSettings { preintegrated: true, step_voxels: 1.3, ..Default::default() }),
    ];
    if ctx.is_some() {
        // The GPU's exact comparison: the same cases with texel loads.
        let nearest: Vec<_> =
            cases.iter().map(|(l, s)| (*l, RenderSettings { interp: Interp::Nearest, ..s.clone() })).collect();
        cases.extend(nearest);
    }
    let (mut frames, mut worst, mut worst_probe) = (0, (f64::INFINITY, 1f64, 1f64), 0f64);
    let mut failures = Vec::new();
    for (vol, tf) in &scenes {
        let vol = Arc::new(vol.clone());
        for (label, base) in &cases {
            let bounds = match (caster, base.interp) {
                (Caster::Gpu, Interp::Trilinear) => &GPU_TRILINEAR,
                _ => &EXACT,
            };
            for (k, yaw, pitch) in [(4u8, 30.0, 15.0), (8, 200.0, -40.0)] {
                let settings = RenderSettings { layers: LayerCount::Fixed(k), ..base.clone() };
                let cam = Camera::orbit(vol.bounding_radius(), yaw, pitch, 0.0, 0.8, 45.0, Viewport::new(121, 93));
                let lut = settings.lut(tf);
                let axis = DepthAxis::of(&cam);
                let (lo, hi) = (0.0f32, 2.0 * vol.bounding_radius() as f32 + cam.eye_position().length() as f32);
                let hist = std::sync::Mutex::new(vec![0f64; 256]);
                Reference::new(&vol, &lut, &settings).with_cut(Cut::Histogram(axis, lo, hi, &hist)).render(&cam);
                let want_hist = hist.into_inner().unwrap();
                let what = format!("{name} {} {label} {:?} {k} layers yaw {yaw}", vol.name, settings.interp);
                let min_apart = MIN_APART_VOXELS * vol.unit_step() as f32;
                let slabs = Slabs::from_histogram(&want_hist, lo, hi, k as usize, min_apart);
                let bins = ProbeBins { axis, lo, hi, bins: 256 };
                let cutter: Box<dyn render_backend::LayerCaster> = match (caster, &ctx) {
                    (Caster::Simd(path), _) => {
                        let cfg = CpuConfig { simd: path, ..Default::default() };
                        Box::new(CpuRenderer::new(vol.clone(), tf, settings.clone(), cfg).unwrap())
                    }
                    (Caster::Gpu, Some(ctx)) => Box::new(
                        GpuRenderer::new(ctx, vol.clone(), tf, settings.clone(), GpuConfig::default()).unwrap(),
                    ),
                    (Caster::Gpu, None) => unreachable!("returned above"),
                };
                let got_hist = cutter.probe(&cam, &settings, bins).unwrap();
                let got = cutter.render_slabs(&cam, &settings, axis, &slabs).unwrap();
                // Cumulative: a contribution within rounding of a bin edge moves to the next bin,
                // which moves the cumulative sum at that edge only.
                let mass: f64 = want_hist.iter().sum();
                let (mut ca, mut cb, mut off) = (0f64, 0f64, 0f64);
                for (a, b) in want_hist.iter().zip(&got_hist) {
                    (ca, cb) = (ca + a, cb + b);
                    off = off.max((ca - cb).abs());
                }
                worst_probe = worst_probe.max(off / mass);
                assert!(mass > 1.0 && off <= bounds.probe * mass, "{what}: probe off by {off} of {mass}");
                if bounds.same_slabs {
                    let theirs = Slabs::from_histogram(&got_hist, lo, hi, k as usize, min_apart);
                    assert_eq!(slabs, theirs, "{what}: slabs");
                }
                assert!(!slabs.bounds.is_empty(), "{what}: the scene has one slab only");
                let want = Reference::new(&vol, &lut, &settings).with_cut(Cut::Slabs(axis, &slabs)).render(&cam).frame;
                let got = got.frame;
                assert_eq!(got.layers.len(), want.layers.len(), "{what}");
                got.check_layers().unwrap_or_else(|e| panic!("{what}: {e}"));
                let n = want.pixel_count();
                let base_frame = Frame25D { layers: Vec::new(), normals: None, ..want.clone() };
                let mut layered = 0;
                for (l, (a, b)) in want.layers.iter().zip(&got.layers).enumerate() {
                    let psnr = reprojection::metrics::psnr_masked(&a.color, &b.color, |_| true);
                    let psnr = if psnr.is_nan() { f64::INFINITY } else { psnr };
                    let present = |x: &reprojection::Layer, i: usize| x.front.code(i) != 0;
                    let both: Vec<usize> = (0..n).filter(|&i| present(a, i) && present(b, i)).collect();
                    let same = (0..n).filter(|&i| present(a, i) == present(b, i)).count() as f64 / n as f64;
                    let step = bounds.ends_within_step.then(|| settings.step(&vol) as f64);
                    let plane = |d: &reprojection::DepthBuffer| Frame25D { depth: d.clone(), ..base_frame.clone() };
                    let (mut af, bf, mut ab, bb) = (plane(&a.front), plane(&b.front), plane(&a.back), plane(&b.back));
                    let off = both
                        .iter()
                        .filter(|&&i| !(ends_agree(&mut af, &bf, i, step) && ends_agree(&mut ab, &bb, i, step)))
                        .count();
                    let ends = 1.0 - off as f64 / n as f64;
                    if l > 0 {
                        layered += (0..n).filter(|&i| present(a, i)).count();
                    }
                    worst = (worst.0.min(psnr), worst.1.min(same), worst.2.min(ends));
                    if std::env::var("VOXWARP_PRINT").is_ok() {
                        println!("{what}: layer {l} PSNR {psnr:.1} dB, presence {same:.4}, ends {ends:.4}");
                    }
                    if psnr < bounds.min_psnr || same < bounds.min_present || ends < bounds.min_ends {
                        failures.push(format!(
                            "{what}: layer {l} PSNR {psnr:.1} dB, presence agrees on {same:.4}, ends on {ends:.4}"
                        ));
                    }
                }
                assert!(layered > n / 10, "{what}: only {layered} segments behind the first in {n} pixels");
                let main = reprojection::metrics::psnr_masked(&want.color, &got.color, |_| true);
                assert!(main.is_nan() || main >= bounds.min_psnr, "{what}: composite PSNR {main:.1} dB");
                frames += 1;
            }
        }
    }
    println!(
        "{name}: {frames} layered frames; worst layer PSNR {:.1} dB, presence agreeing {:.5}, ends {:.5}, probe off \
         by {worst_probe:.2e} of its mass",
        worst.0, worst.1, worst.2
    );
    assert!(failures.is_empty(), "{} layers out of tolerance:\n{}", failures.len(), failures.join("\n"));
}

macro_rules! layer_casters {
    ($($name:ident => $caster:expr),*) => {$(
        #[test]
        fn $name() {
            layers_match_the_reference($caster);
        }
    )*};
}

layer_casters!(avx512_layers_match_the_reference => Caster::Simd(render_backend::cpu::SimdPath::Avx512),
               avx2_layers_match_the_reference => Caster::Simd(render_backend::cpu::SimdPath::Avx2),
               sse41_layers_match_the_reference => Caster::Simd(render_backend::cpu::SimdPath::Sse41),
               scalar_packets_layers_match_the_reference => Caster::Simd(render_backend::cpu::SimdPath::Scalar),
               gpu_layers_match_the_reference => Caster::Gpu);
