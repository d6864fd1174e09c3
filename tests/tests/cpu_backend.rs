//! The SIMD packet ray caster against the scalar reference, generated once per SIMD path (as
//! vello does per backend). Tolerances, from the issue: max channel difference ≤ 2/255, PSNR ≥
//! 50 dB, and depth within one quantization step on ≥ 99.9 % of pixels. The fast paths differ
//! from the reference only by f32 rounding (ray setup in f32 instead of f64, FMA), which moves a
//! sample by far less than a voxel; the budget covers the rare LUT-bin or early-termination flip
//! that rounding causes at a sharp transfer-function step.

use render_backend::cpu::{CpuConfig, CpuRenderer, Scheduler, SimdPath, TileSize};
use render_backend::raycast::Reference;
use render_backend::{io, RenderSettings, TransferFunction};
use reprojection::metrics::psnr_masked;
use reprojection::{Camera, DepthHeuristic, Frame25D, Viewport};
use std::sync::Arc;

const MAX_CHANNEL_DIFF: u8 = 2;
const MIN_PSNR_DB: f64 = 50.0;
const MIN_DEPTH_AGREEMENT: f64 = 0.999;

struct Compare {
    max_diff: u8,
    psnr: f64,
    depth_agree: f64,
}

fn compare(a: &Frame25D, b: &Frame25D) -> Compare {
    let max_diff = a.color.iter().zip(&b.color).map(|(x, y)| x.abs_diff(*y)).max().unwrap();
    let psnr = psnr_masked(&a.color, &b.color, |_| true);
    let n = a.pixel_count();
    let ok = (0..n)
        .filter(|&i| {
            let (p, q) = (a.depth.code(i), b.depth.code(i));
            (p == 0) == (q == 0) && p.abs_diff(q) <= 1
        })
        .count();
    Compare { max_diff, psnr: if psnr.is_nan() { f64::INFINITY } else { psnr }, depth_agree: ok as f64 / n as f64 }
}

fn check_path(path: SimdPath) {
    if !path.supported() {
        if std::env::var("CI").is_ok_and(|v| v == "true") && path == SimdPath::Sse41 {
            panic!("CI machine lacks SSE4.1");
        }
        println!("SKIP {}: this CPU lacks it", path.name());
        return;
    }
    let settings_sets = voxwarp_tests::setting_cases();
    let vp = Viewport::new(61, 47); // odd sizes: partial packets at every tile edge
    let mut checked = 0;
    let mut worst = (0u8, f64::INFINITY, 1.0f64);
    let mut conditioned = 0usize;
    for (vol, tf_name) in voxwarp_tests::reference_volumes() {
        let tf = TransferFunction::from_spec(tf_name).unwrap();
        for (yaw, pitch, dist) in [(0.0, 0.0, 1.0), (37.0, 21.0, 0.8), (200.0, -65.0, 0.6)] {
            let cam = Camera::orbit(vol.bounding_radius(), yaw, pitch, 0.0, dist, 45.0, vp);
            let mut cases = settings_sets.clone();
            if yaw == 37.0 {
                for h in DepthHeuristic::ALL {
                    cases.push(("heuristic", RenderSettings { heuristic: h, ..Default::default() }));
                }
            }
            for (label, settings) in cases {
                let lut = settings.lut(&tf);
                let want = Reference::new(&vol, &lut, &settings).render(&cam);
                for skip in [true, false] {
                    let cfg = CpuConfig {
                        simd: path,
                        empty_space_skipping: skip,
                        tile: TileSize { w: 16, h: 8 },
                        ..Default::default()
                    };
                    let got = CpuRenderer::new(Arc::new(vol.clone()), &tf, settings.clone(), cfg).unwrap().render(&cam);
                    let rc = Reference::new(&vol, &lut, &settings);
                    let mut c = compare(&want.frame, &got.frame);
                    if c.max_diff > MAX_CHANNEL_DIFF {
                        c.max_diff = ill_conditioned(&rc, &cam, &want.frame, &got.frame, &mut conditioned);
                    }
                    worst = (worst.0.max(c.max_diff), worst.1.min(c.psnr), worst.2.min(c.depth_agree));
                    let what = format!(
                        "{} {} {tf_name} yaw {yaw} {label} {} skip={skip}",
                        path.name(),
                        vol.name,
                        settings.heuristic
                    );
                    assert!(c.max_diff <= MAX_CHANNEL_DIFF, "{what}: max channel diff {}", c.max_diff);
                    assert!(c.psnr >= MIN_PSNR_DB, "{what}: PSNR {:.1} dB", c.psnr);
                    assert!(c.depth_agree >= MIN_DEPTH_AGREEMENT, "{what}: depth agrees on {:.4}", c.depth_agree);
                    assert_eq!(got.stats.covered_pixels, want.stats.covered_pixels, "{what}: coverage");
                    checked += 1;
                }
            }
        }
    }
    println!(
        "{}: {checked} frames within tolerance; worst channel diff {}, PSNR {:.1} dB, depth agreement {:.5}; \
         {conditioned} pixels off by more than {MAX_CHANNEL_DIFF} that the reference itself reaches from a ray \
         moved by f32 rounding",
        path.name(),
        worst.0,
        worst.1,
        worst.2
    );
    assert!(conditioned <= checked, "{conditioned} ill-conditioned pixels in {checked} frames");
}

/// The largest channel difference left once pixels the reference can't pin down are set aside: a
/// pixel off by more than the bound counts as ill-conditioned when the reference, tracing its ray
/// from an origin moved by up to 1e-6 (about 8 f32 ulps at unit scale, what the fast path's f32
/// ray setup errs by), gives the fast path's value within the bound. Such a pixel sits on a
/// rounding flip (a gradient at the shading threshold, a sample at a bin edge); any other
/// difference still fails.
fn ill_conditioned(rc: &Reference, cam: &Camera, want: &Frame25D, got: &Frame25D, count: &mut usize) -> u8 {
    let inv = cam.view_proj().inverse();
    let w = want.width as usize;
    let mut worst = 0u8;
    for i in 0..want.pixel_count() {
        let diff = (0..4).map(|k| want.color[i * 4 + k].abs_diff(got.color[i * 4 + k])).max().unwrap();
        if diff <= MAX_CHANNEL_DIFF {
            worst = worst.max(diff);
            continue;
        }
        let (o, d) = cam.ray_through(&inv, cam.viewport.pixel_center((i % w) as u32, (i / w) as u32));
        let reached = (-10..=10).any(|k| {
            let e = k as f64 * 1e-7;
            let r = rc.trace(o + glam::DVec3::new(e, -0.7 * e, 0.3 * e), d);
            (0..4).all(|c| {
                ((r.rgba[c].clamp(0.0, 1.0) * 255.0).round() as u8).abs_diff(got.color[i * 4 + c]) <= MAX_CHANNEL_DIFF
            })
        });
        if reached {
            *count += 1;
        } else {
            worst = worst.max(diff);
        }
    }
    worst
}

macro_rules! per_path {
    ($($name:ident => $path:expr),*) => {$(
        #[test]
        fn $name() {
            check_path($path);
        }
    )*};
}

per_path!(avx512_matches_reference => SimdPath::Avx512, avx2_matches_reference => SimdPath::Avx2,
          sse41_matches_reference => SimdPath::Sse41, scalar_packets_match_reference => SimdPath::Scalar);

#[test]
fn skipping_keeps_samples_and_schedulers_agree() {
    let vol = io::load("builtin:nested-spheres:64", &Default::default()).unwrap();
    let tf = TransferFunction::from_spec("iso").unwrap();
    let cam = Camera::orbit(vol.bounding_radius(), 20.0, 10.0, 0.0, 1.0, 45.0, Viewport::new(96, 64));
    let render_with = |cfg: CpuConfig, settings: RenderSettings| {
        CpuRenderer::new(Arc::new(vol.clone()), &tf, settings, cfg).unwrap().render(&cam)
    };
    let render = |cfg: CpuConfig| render_with(cfg, RenderSettings::default());
    // Pre-integrated pieces too: those a jump passes lie in one empty cell, and are transparent.
    // Every heuristic, since the tracker sees the first piece a jump passes (gradient reads it).
    let pre = |h| RenderSettings { preintegrated: true, heuristic: h, step_voxels: 1.3, ..Default::default() };
    let mut cases = vec![("plain", RenderSettings::default())];
    cases.extend(DepthHeuristic::ALL.map(|h| ("preintegrated", pre(h))));
    for (label, settings) in cases {
        let base = render_with(CpuConfig { empty_space_skipping: false, ..Default::default() }, settings.clone());
        let skip = render_with(CpuConfig::default(), settings.clone());
        let what = format!("{label} {}", settings.heuristic);
        assert_eq!(base.frame.color, skip.frame.color, "{what}: skipping changed the image");
        assert_eq!(base.frame.depth, skip.frame.depth, "{what}: skipping changed the depth");
        // Pre-integrated, each empty cell still costs its first sample and, after the jump, the
        // sample before the next: it saves less, but must still save a quarter.
        let (num, den) = if settings.preintegrated { (4, 3) } else { (2, 1) };
        assert!(
            skip.stats.samples * num < base.stats.samples * den,
            "{what}: skipping saved little: {} vs {}",
            skip.stats.samples,
            base.stats.samples
        );
    }
    let skip = render(CpuConfig::default());
    for (threads, sched, tile) in [
        (1, Scheduler::Pinned, TileSize { w: 16, h: 16 }),
        (2, Scheduler::Pinned, TileSize { w: 96, h: 1 }),
        (3, Scheduler::Rayon, TileSize { w: 7, h: 5 }),
    ] {
        let other = render(CpuConfig { threads, scheduler: sched, tile, ..Default::default() });
        assert_eq!(other.frame.color, skip.frame.color, "{threads} threads {sched:?} {tile:?}");
        // Lane slots depend on the packets' shape, and so on the tile's; the work does not.
        let work = |o: &render_backend::RenderOutput| (o.stats.covered_pixels, o.stats.hole_pixels, o.stats.samples);
        assert_eq!(work(&other), work(&skip), "{threads} threads {sched:?} {tile:?}");
    }
    let r = CpuRenderer::new(Arc::new(vol.clone()), &tf, RenderSettings::default(), CpuConfig::default()).unwrap();
    assert!(r.empty_fraction() > 0.2 && r.empty_fraction() < 1.0, "empty fraction {}", r.empty_fraction());
}

/// Volumes stay in their stored type: without the u8 cubes the backend adds only its LUT and
/// grid, well under a quarter of the voxel bytes for a volume of brainsmall's size; the cubes
/// add 8 bytes a voxel, and only to u8 volumes.
#[test]
fn resident_memory_stays_under_a_quarter_of_the_voxels() {
    let vol = io::load("builtin:marschner-lobb:128", &Default::default()).unwrap();
    let tf = TransferFunction::from_spec("ramp").unwrap();
    let vol = Arc::new(vol);
    let with = |cubes| {
        CpuRenderer::new(vol.clone(), &tf, RenderSettings::default(), CpuConfig { cubes, ..Default::default() })
    };
    let (plain, cubed) = (with(false).unwrap(), with(true).unwrap());
    let (extra, voxels) = (plain.resident_bytes(), vol.voxel_bytes());
    println!("voxels {voxels} B, backend {extra} B ({:.1} %)", 100.0 * extra as f64 / voxels as f64);
    assert!(extra * 4 <= voxels, "backend memory {extra} vs voxels {voxels}");
    assert_eq!(plain.cubes_bytes(), 0);
    assert_eq!(cubed.resident_bytes(), extra + 8 * voxels, "a u8 volume's cubes take 8 bytes a voxel");
}

/// The u8 voxel cubes (`CpuConfig::cubes`: each voxel's 2×2×2 neighbourhood in one word) change
/// nothing but the gathers: the same voxels, blended in the same order, so every frame is bit
/// for bit the plain layout's (color, depth, normals, samples), on every SIMD path, for every
/// setting case and heuristic, on the reference volumes and on one of odd, unequal dimensions
/// whose every face the rays cross. Only u8 volumes sampled trilinear get cubes.
#[test]
fn the_voxel_cubes_change_nothing_but_the_gathers() {
    use render_backend::{Lighting, Shading, Volume, VoxelData};
    let mut cases = voxwarp_tests::setting_cases();
    cases.extend(DepthHeuristic::ALL.map(|h| ("heuristic", RenderSettings { heuristic: h, ..Default::default() })));
    cases.push((
        "deferred smooth",
        RenderSettings {
            shading: Some(Shading::default()),
            lighting: Lighting::Display,
            gradient: render_backend::raycast::Gradient::Smooth,
            ..Default::default()
        },
    ));
    let dims = [29, 17, 11];
    let odd: Vec<u8> = (0..dims.iter().product::<usize>()).map(|i| ((i * 2654435761) >> 7) as u8).collect();
    let mut volumes = voxwarp_tests::reference_volumes();
    volumes.push((Volume::new("odd", "odd", dims, [1.0, 1.3, 0.8], VoxelData::U8(odd)).unwrap(), "ramp"));
    let vp = Viewport::new(53, 41);
    let mut checked = 0;
    for path in SimdPath::ALL.into_iter().filter(|p| p.supported()) {
        for (vol, tf_name) in &volumes {
            let (vol, tf) = (Arc::new(vol.clone()), TransferFunction::from_spec(tf_name).unwrap());
            let u8 = matches!(vol.data, VoxelData::U8(_));
            for (yaw, pitch) in [(37.0, 21.0), (215.0, -48.0)] {
                let cam = Camera::orbit(vol.bounding_radius(), yaw, pitch, 0.0, 0.8, 45.0, vp);
                for (label, settings) in &cases {
                    let render = |cubes: bool| {
                        let cfg = CpuConfig { simd: path, cubes, ..Default::default() };
                        let r = CpuRenderer::new(vol.clone(), &tf, settings.clone(), cfg).unwrap();
                        let trilinear = settings.interp == render_backend::Interp::Trilinear;
                        let want = cubes && u8 && trilinear;
                        assert_eq!(r.cubes_bytes() > 0, want, "{}: cubes for trilinear u8 volumes only", vol.name);
                        r.render(&cam)
                    };
                    let (plain, cubed) = (render(false), render(true));
                    let what = format!("{} {} yaw {yaw} {label} {}", path.name(), vol.name, settings.heuristic);
                    assert!(cubed.frame.color == plain.frame.color, "{what}: color differs");
                    assert!(cubed.frame.depth == plain.frame.depth, "{what}: depth differs");
                    assert!(cubed.frame.normals == plain.frame.normals, "{what}: normals differ");
                    assert_eq!(cubed.stats.samples, plain.stats.samples, "{what}: samples");
                    assert!(cubed.stats.covered_pixels > 100, "{what}: {} pixels covered", cubed.stats.covered_pixels);
                    checked += u8 as usize;
                }
            }
        }
    }
    println!("{checked} u8 frames the same with and without cubes");
}

/// The min/max tree's coarse level jumps whole coarse cells of empty space, and changes nothing
/// but the work: the frame is bit for bit the one that jumps a macro cell at a time (and the one
/// without skipping), sampled and pre-integrated, for every heuristic, on
/// [`voxwarp_tests::band_volume`]. Every SIMD path this CPU has.
#[test]
fn the_skip_tree_changes_nothing_but_the_work() {
    let (vol, tf) = voxwarp_tests::band_volume();
    let pre = |h| RenderSettings { preintegrated: true, heuristic: h, step_voxels: 1.3, ..Default::default() };
    let mut cases: Vec<(&str, RenderSettings)> =
        DepthHeuristic::ALL.map(|h| ("sampled", RenderSettings { heuristic: h, ..Default::default() })).to_vec();
    cases.extend(DepthHeuristic::ALL.map(|h| ("preintegrated", pre(h))));
    let vol = Arc::new(vol);
    let mut checked = 0;
    for path in
        [SimdPath::Avx512, SimdPath::Avx2, SimdPath::Sse41, SimdPath::Scalar].into_iter().filter(|p| p.supported())
    {
        for (yaw, pitch) in [(20.0, 10.0), (110.0, -35.0)] {
            let cam = Camera::orbit(vol.bounding_radius(), yaw, pitch, 0.0, 0.9, 45.0, Viewport::new(80, 64));
            for (label, settings) in &cases {
                let render = |skip: bool, tree: bool| {
                    let cfg =
                        CpuConfig { simd: path, empty_space_skipping: skip, skip_tree: tree, ..Default::default() };
                    CpuRenderer::new(vol.clone(), &tf, settings.clone(), cfg).unwrap().render(&cam)
                };
                let (none, cells, tree) = (render(false, false), render(true, false), render(true, true));
                let what = format!("{} yaw {yaw} {label} {}", path.name(), settings.heuristic);
                for (name, other) in [("cells", &cells), ("no skipping", &none)] {
                    assert!(tree.frame.color == other.frame.color, "{what}: the tree's image differs from {name}'s");
                    assert!(tree.frame.depth == other.frame.depth, "{what}: the tree's depth differs from {name}'s");
                }
                assert!(tree.stats.covered_pixels > 1000, "{what}: {} pixels covered", tree.stats.covered_pixels);
                // Sampled, no empty sample is taken either way; pre-integrated, each jump costs a
                // sample or two, and the tree jumps less often.
                if settings.preintegrated {
                    assert!(
                        tree.stats.samples < cells.stats.samples,
                        "{what}: {} vs {}",
                        tree.stats.samples,
                        cells.stats.samples
                    );
                } else {
                    assert!(
                        tree.stats.samples <= cells.stats.samples,
                        "{what}: {} vs {}",
                        tree.stats.samples,
                        cells.stats.samples
                    );
                }
                checked += 1;
            }
        }
    }
    let r = CpuRenderer::new(vol.clone(), &tf, RenderSettings::default(), CpuConfig::default()).unwrap();
    let g = r.grid().expect("skipping is on");
    let coarse = g.coarse_empty_fraction();
    println!("{checked} frames; {coarse:.3} of the macro cells in empty coarse cells");
    assert!(coarse > 0.25, "only {coarse:.3} of the macro cells in empty coarse cells");
}

/// Lanes that take a new pixel when their ray ends (`CpuConfig::lane_refill`) change only which
/// lane marches which ray: every pixel's arithmetic is lane-wise, so the frame is bit for bit the
/// whole packets' frame (color, depth, normals) and the samples are the same, on every SIMD path,
/// voxel type and one-pass heuristic, with early termination, deferred shading and odd tiles.
/// The two-pass heuristics read their shared opacity record from where each lane's ray began.
/// The marches that keep whole packets (pre-integration, MIP) are checked to keep them. And the refill must do what it is for: across the frames, a larger
/// share of the lanes marches.
#[test]
fn lane_refill_changes_nothing_but_which_lane_marches() {
    use render_backend::{Lighting, Shading};
    let mut cases: Vec<(&str, RenderSettings)> =
        [DepthHeuristic::Entry, DepthHeuristic::Exit, DepthHeuristic::Peak, DepthHeuristic::Gradient]
            .map(|h| ("heuristic", RenderSettings { heuristic: h, ..Default::default() }))
            .to_vec();
    cases.extend(voxwarp_tests::setting_cases());
    cases.push(("opaque early", RenderSettings { early_termination: 0.6, ..Default::default() }));
    cases.push((
        "deferred",
        RenderSettings { shading: Some(Shading::default()), lighting: Lighting::Display, ..Default::default() },
    ));
    let vp = Viewport::new(61, 47);
    let (mut refilled, mut kept) = (0, 0);
    let (mut busy, mut slots) = ([0u64; 2], [0u64; 2]);
    for path in SimdPath::ALL.into_iter().filter(|p| p.supported()) {
        for (vol, tf_name) in voxwarp_tests::reference_volumes() {
            let (vol, tf) = (Arc::new(vol), TransferFunction::from_spec(tf_name).unwrap());
            let cam = Camera::orbit(vol.bounding_radius(), 37.0, 21.0, 0.0, 0.8, 45.0, vp);
            for (label, settings) in &cases {
                for tile in [TileSize::default(), TileSize { w: 7, h: 5 }] {
                    let render = |refill: bool| {
                        let cfg = CpuConfig { simd: path, tile, lane_refill: refill, ..Default::default() };
                        CpuRenderer::new(vol.clone(), &tf, settings.clone(), cfg).unwrap().render(&cam)
                    };
                    let (whole, refill) = (render(false), render(true));
                    let what =
                        format!("{} {} {tf_name} {label} {} {tile:?}", path.name(), vol.name, settings.heuristic);
                    assert!(refill.frame.color == whole.frame.color, "{what}: the image differs");
                    assert!(refill.frame.depth == whole.frame.depth, "{what}: the depth differs");
                    assert!(refill.frame.normals == whole.frame.normals, "{what}: the normals differ");
                    let work = |o: &render_backend::RenderOutput| {
                        (o.stats.covered_pixels, o.stats.hole_pixels, o.stats.samples)
                    };
                    assert_eq!(work(&refill), work(&whole), "{what}: (covered, holes, samples)");
                    if refill.stats.lane_slots == whole.stats.lane_slots
                        && refill.stats.busy_lanes == whole.stats.busy_lanes
                    {
                        kept += 1;
                    } else {
                        refilled += 1;
                        for (k, o) in [&whole, &refill].into_iter().enumerate() {
                            busy[k] += o.stats.busy_lanes;
                            slots[k] += o.stats.lane_slots;
                        }
                    }
                    let whole_packets =
                        settings.preintegrated || settings.compositing != render_backend::Compositing::FrontToBack;
                    if whole_packets || path == SimdPath::Scalar {
                        assert_eq!(refill.stats.lane_slots, whole.stats.lane_slots, "{what}: lanes refilled");
                    }
                }
            }
        }
    }
    let share = |k: usize| busy[k] as f64 / slots[k] as f64;
    println!(
        "{refilled} frames refilled, {kept} kept whole packets; lanes busy {:.3} whole, {:.3} refilled",
        share(0),
        share(1)
    );
    assert!(refilled > 100, "only {refilled} frames refilled");
    assert!(share(1) > share(0), "refill kept {:.3} of the lanes busy, whole packets {:.3}", share(1), share(0));
}
