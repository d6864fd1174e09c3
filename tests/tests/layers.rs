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
/// builtin that has both kinds of material, and says why.
#[test]
fn auto_layers_follow_the_transfer_function() {
    for spec in ["marschner-lobb", "nested-spheres", "sphere"] {
        let vol = Arc::new(builtin::from_spec(spec).unwrap());
        let cam = Camera::orbit(vol.bounding_radius(), 30.0, 15.0, 0.0, 0.8, 45.0, Viewport::new(96, 64));
        let settings = RenderSettings { layers: LayerCount::Auto, ..RenderSettings::default() };
        for (tf, want_many) in [("iso", false), ("translucent", true)] {
            let tf = TransferFunction::from_spec(tf).unwrap();
            let out = Renderer::new(vol.clone(), &tf, settings.clone(), BackendKind::Reference)
                .unwrap()
                .render(&cam)
                .unwrap();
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
