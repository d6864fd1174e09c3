//! Sort-last compositing in process: every brick of a k-d tree renders its part of each ray
//! from its own voxels (its held box: owned box and ghost layer), and the parts composited in
//! visibility order give the frame one node renders, for every depth heuristic, at 2, 3, 4 and
//! 8 bricks, opaque and translucent, lit and unlit.
//!
//! One body per caster: the reference bricks against the single-node reference frame, the
//! SIMD bricks ([`CpuBrick`]) against the single-node cpu frame on the same SIMD path.
//!
//! Tolerances: color ≥ 50 dB against the single node, depth codes within ±1 on ≥ 99.9 % of
//! the pixels (the issue's), for both casters. The samples are the same; only the float order
//! of compositing differs (products of the bricks' opacities against one running sum), which
//! could move a threshold crossing or the early-termination sample by one step. Measured:
//! every case here is bit-exact for both casters (infinite PSNR, no depth code off). A brick
//! whose first gradient ignores the sample before it (read from the ghost layer) puts 497 of
//! 7680 gradient depths off.

use render_backend::bricks::KdTree;
use render_backend::cpu::brick::CpuBrick;
use render_backend::cpu::{CpuConfig, CpuRenderer, SimdPath};
use render_backend::grid::MacroGrid;
use render_backend::raycast::{DepthRangeMode, Reference, RenderOutput, RenderSettings, Shading};
use render_backend::sortlast::BrickCaster;
use render_backend::{sortlast, TransferFunction, Volume};
use reprojection::{Camera, DepthHeuristic, Frame25D, Viewport};

fn volume() -> Volume {
    voxwarp_tests::blobs()
}

/// How the bricks' parts reach one image.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Compositing {
    /// Every part to one place, which asks the bricks what it still needs.
    Gather,
    /// Binary swap: finished pieces folded pairwise, the image split over the ranks.
    BinarySwap,
}

/// Which caster renders the bricks, and the single node they are held to.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Caster {
    Reference,
    /// SIMD packets ([`CpuBrick`]) on a path, against the single-node cpu backend on it.
    Cpu(SimdPath),
}

fn casters() -> [Caster; 2] {
    [Caster::Reference, Caster::Cpu(SimdPath::best())]
}

fn composite<C: BrickCaster>(
    how: Compositing,
    vol: &Volume,
    tree: &KdTree,
    casters: &[C],
    s: &RenderSettings,
    cam: &Camera,
) -> Frame25D {
    match how {
        Compositing::Gather => sortlast::render(vol, tree, casters, s, cam),
        Compositing::BinarySwap => sortlast::render_binary_swap(vol, tree, casters, s, cam),
    }
    .unwrap()
    .frame
}

fn compare_by(by: Caster, how: Compositing, vol: &Volume, tf: &str, s: &RenderSettings, cam: &Camera, n: usize) {
    let tf_ = TransferFunction::from_spec(tf).unwrap();
    let lut = s.lut(&tf_);
    let (tree, bricks) = bricks(vol, n);
    // The single node as `Backend` runs it: cast at the raw precision, then settled.
    let raw = RenderSettings { depth_precision: s.raw_precision(), ..s.clone() };
    let (single, composited) = match by {
        Caster::Reference => {
            let casters = reference_casters(vol, &tree, &bricks, &lut, s);
            (settled(Reference::new(vol, &lut, &raw).render(cam), vol, s), composite(how, vol, &tree, &casters, s, cam))
        }
        Caster::Cpu(simd) => {
            let cfg = CpuConfig { simd, ..Default::default() };
            let single = CpuRenderer::new(std::sync::Arc::new(vol.clone()), &tf_, raw.clone(), cfg).unwrap();
            let casters: Vec<CpuBrick> = tree
                .bricks
                .iter()
                .zip(&bricks)
                .map(|(b, v)| CpuBrick::new(vol, v, b, &lut, s, Some(&MacroGrid::build(v)), cfg.simd))
                .collect();
            (settled(single.render(cam), vol, s), composite(how, vol, &tree, &casters, s, cam))
        }
    };
    let what = format!("{by:?} {how:?}: {tf}, {:?}, {n} bricks, shading {}", s.heuristic, s.shading.is_some());
    let db = reprojection::metrics::psnr(&single.color, &composited.color);
    let px = single.color.len() / 4;
    let off = (0..px).filter(|&i| single.depth.code(i).abs_diff(composited.depth.code(i)) > 1).count();
    if std::env::var_os("VOXWARP_PRINT").is_some() {
        let moved = (0..px).filter(|&i| single.depth.code(i) != composited.depth.code(i)).count();
        let colors = single.color.iter().zip(&composited.color).filter(|(a, b)| a != b).count();
        eprintln!("{what}: {db:.1} dB, {colors} color bytes differ, {moved} depth codes moved, {off} by more than 1");
    }
    assert!(db >= 50.0, "{what}: color {db:.1} dB");
    assert!(off as f64 <= 0.001 * px as f64, "{what}: {off} of {px} depth codes off by more than 1");
}

/// A k-d tree of `n` bricks, and each brick's held voxels (the whole volume's value range).
fn bricks(vol: &Volume, n: usize) -> (KdTree, Vec<Volume>) {
    let tree = KdTree::build(vol.dims, n, &|r| r.iter().map(|a| a.len() as u64).product()).unwrap();
    let bricks = tree
        .bricks
        .iter()
        .map(|b| {
            let mut v = crop(vol, &b.held);
            v.set_value_range(vol.value_range);
            v
        })
        .collect();
    (tree, bricks)
}

/// A reference caster per brick of `tree`, over `geometry`, from each brick's held voxels.
fn reference_casters<'a>(
    geometry: &'a Volume,
    tree: &KdTree,
    data: &'a [Volume],
    lut: &'a render_backend::Lut,
    s: &'a RenderSettings,
) -> Vec<Reference<'a>> {
    tree.bricks.iter().zip(data).map(|(b, v)| Reference::brick(geometry, v, &b.owned, &b.held, lut, s)).collect()
}

fn settled(mut out: RenderOutput, vol: &Volume, s: &RenderSettings) -> Frame25D {
    out.settle(s, s.step(vol) as f64);
    out.frame
}

fn crop(v: &Volume, r: &render_backend::bricks::Region) -> Volume {
    v.crop(r).unwrap()
}

fn cameras(vol: &Volume) -> Vec<Camera> {
    let vp = Viewport::new(96, 80);
    let r = vol.bounding_radius();
    vec![Camera::orbit(r, 30.0, 20.0, 0.0, 1.1, 40.0, vp), Camera::orbit(r, 200.0, -35.0, 10.0, 1.3, 40.0, vp)]
}

/// Both methods. Binary swap folds finished pieces in the order partners meet, so only the
/// float sums of color differ from the single node's (the same tolerances hold; the samples,
/// early termination and threshold crossings are the single node's).
#[test]
fn composited_bricks_are_the_single_node_frame_for_every_heuristic() {
    let vol = volume();
    for by in casters() {
        for how in [Compositing::Gather, Compositing::BinarySwap] {
            for tf in ["ramp", "iso:0.3"] {
                for h in DepthHeuristic::ALL {
                    let s = RenderSettings { heuristic: h, ..Default::default() };
                    for cam in cameras(&vol) {
                        for n in [2, 3, 4, 8] {
                            compare_by(by, how, &vol, tf, &s, &cam, n);
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn lit_and_unterminated_frames_composite_too() {
    let vol = volume();
    let cam = cameras(&vol)[0];
    use DepthHeuristic::{EntryExitMean, Exit, Gradient, RelativeThreshold};
    for by in casters() {
        for how in [Compositing::Gather, Compositing::BinarySwap] {
            for h in [RelativeThreshold, EntryExitMean, Gradient, Exit] {
                let lit = RenderSettings { heuristic: h, shading: Some(Shading::default()), ..Default::default() };
                compare_by(by, how, &vol, "ramp", &lit, &cam, 5);
                let whole = RenderSettings { heuristic: h, early_termination: 1.0, ..Default::default() };
                compare_by(by, how, &vol, "iso:0.3", &whole, &cam, 7);
            }
        }
    }
}

/// Depth fitted to the content (`--depth-range content`, `--depth-bits auto`): the composited
/// frame is fitted as the single node's is, over the same (tighter than the box's) range.
#[test]
fn depth_fitted_to_the_content_composites_too() {
    let vol = volume();
    let cam = cameras(&vol)[1];
    let boxed = composite_frame(&vol, &cam, &RenderSettings::default());
    for auto in [false, true] {
        let s = RenderSettings { depth_range: DepthRangeMode::Content, depth_bits_auto: auto, ..Default::default() };
        for by in casters() {
            for how in [Compositing::Gather, Compositing::BinarySwap] {
                compare_by(by, how, &vol, "iso:0.3", &s, &cam, 4);
            }
        }
        let fitted = composite_frame(&vol, &cam, &s);
        let span = |f: &Frame25D| f.depth_range.far - f.depth_range.near;
        assert!(
            span(&fitted) < 0.8 * span(&boxed),
            "auto {auto}: the composited frame's range {:?} is not fitted (the box's {:?})",
            fitted.depth_range,
            boxed.depth_range
        );
        let holes = |f: &Frame25D| (0..f.pixel_count()).filter(|&i| f.depth.is_hole(i)).count();
        assert_eq!(holes(&fitted), holes(&boxed), "auto {auto}: fitting moved coverage");
    }
}

/// Four reference bricks, gathered.
fn composite_frame(vol: &Volume, cam: &Camera, s: &RenderSettings) -> Frame25D {
    let lut = s.lut(&TransferFunction::from_spec("iso:0.3").unwrap());
    let (tree, bricks) = bricks(vol, 4);
    let casters = reference_casters(vol, &tree, &bricks, &lut, s);
    composite(Compositing::Gather, vol, &tree, &casters, s, cam)
}

/// The SIMD bricks on every path this CPU has (packets of 16, 8, 4 and 1 rays), over u8, u16
/// and f32 voxels: the gathers of each type read a brick's own voxels.
#[test]
fn every_simd_path_and_voxel_type_composites_bricks() {
    use render_backend::VoxelData;
    let u8s = volume();
    let VoxelData::U8(raw) = &u8s.data else { panic!("blobs is u8") };
    let typed = |data: VoxelData| Volume::new("typed", "typed", u8s.dims, u8s.spacing, data).unwrap();
    let u16s = typed(VoxelData::U16(raw.iter().map(|&v| v as u16 * 256 + (v as u16 & 0xff)).collect()));
    let f32s = typed(VoxelData::F32(raw.iter().map(|&v| (v as f32 / 255.0).powf(1.5) * 3.0 - 1.0).collect()));
    let cam = cameras(&u8s)[1];
    for simd in SimdPath::ALL.into_iter().filter(|p| p.supported()) {
        for vol in [&u8s, &u16s, &f32s] {
            for h in [DepthHeuristic::Gradient, DepthHeuristic::RelativeThreshold, DepthHeuristic::Threshold] {
                let s = RenderSettings { heuristic: h, shading: Some(Shading::default()), ..Default::default() };
                for how in [Compositing::Gather, Compositing::BinarySwap] {
                    compare_by(Caster::Cpu(simd), how, vol, "ramp", &s, &cam, 3);
                }
            }
        }
    }
}

/// A part's own opacity steps ([`sortlast::Partial::own`]) answer as the brick does when
/// asked from 0 for a target at each step's opacity and between it and the one before, on
/// both casters, for the three threshold heuristics; and they are there wherever the part's
/// opacity reaches its target.
#[test]
fn a_parts_own_crossing_is_the_answer_to_its_ask() {
    let vol = volume();
    let cam = cameras(&vol)[0];
    for h in [DepthHeuristic::Threshold, DepthHeuristic::RelativeThreshold, DepthHeuristic::EntryExitMean] {
        let s = RenderSettings { heuristic: h, ..Default::default() };
        let lut = s.lut(&TransferFunction::from_spec("ramp").unwrap());
        let (tree, data) = bricks(&vol, 3);
        let reference = reference_casters(&vol, &tree, &data, &lut, &s);
        let cpu: Vec<CpuBrick> = tree
            .bricks
            .iter()
            .zip(&data)
            .map(|(b, v)| CpuBrick::new(&vol, v, b, &lut, &s, Some(&MacroGrid::build(v)), SimdPath::best()))
            .collect();
        let casters: [Vec<&dyn BrickCaster>; 2] =
            [reference.iter().map(|c| c as &dyn BrickCaster).collect(), cpu.iter().map(|c| c as _).collect()];
        for (by, casters) in ["reference", "cpu"].iter().zip(&casters) {
            for (b, c) in casters.iter().enumerate() {
                let parts = c.partials(&cam);
                // Per step: a target at its opacity, and one halfway up from the opacity before.
                let mut asked: Vec<sortlast::Ask> = vec![];
                let (mut runs, mut longer) = (0, 0);
                for (i, p) in parts.iter().enumerate() {
                    let Some(own) = p.own else { continue };
                    runs += 1;
                    let mut before = own.from;
                    for &(t, after) in own.steps.iter().take_while(|s| !s.0.is_nan()) {
                        for target in [after, before + (after - before) * 0.5] {
                            if target > before {
                                asked.push((i as u32, 0.0, target));
                                assert_eq!(own.crossing(target), Some(t));
                            }
                        }
                        before = after;
                    }
                    longer += !own.steps[1].0.is_nan() as usize;
                }
                assert!(runs > 100, "{by} {h:?} brick {b}: only {runs} parts bring their steps");
                assert!(longer > 10, "{by} {h:?} brick {b}: only {longer} runs hold a second step");
                let answers = c.answer(&cam, &asked);
                for (q, a) in asked.iter().zip(&answers) {
                    let own = parts[q.0 as usize].own.and_then(|o| o.crossing(q.2));
                    assert_eq!(
                        own, a.crossed,
                        "{by} {h:?} brick {b} pixel {} target {}: own steps against the ask",
                        q.0, q.2
                    );
                }
                // Every part whose opacity reaches its target brings the crossing: the level,
                // or (a share of its own opacity) any opacity at all.
                let reaches = |p: &sortlast::Partial| match h {
                    DepthHeuristic::Threshold => p.rgba[3] >= s.threshold,
                    _ => p.rgba[3] > 0.0,
                };
                let missing = parts.iter().filter(|p| p.own.is_none() && reaches(p)).count();
                assert_eq!(missing, 0, "{by} {h:?} brick {b}: parts that reach their target without its crossing");
            }
        }
    }
}

#[test]
fn settings_the_bricks_cannot_composite_are_refused() {
    let s = RenderSettings { preintegrated: true, ..Default::default() };
    assert!(sortlast::check_settings(&s).unwrap_err().to_string().contains("pre-integrated"));
    let s = RenderSettings { step_voxels: 2.0, ..Default::default() };
    assert!(sortlast::check_settings(&s).unwrap_err().to_string().contains("one voxel"));
    assert!(sortlast::check_settings(&RenderSettings::default()).is_ok());
}

/// The protocol ranks follow, in one process: each brick renders its parts of the whole image
/// (sent as floats), the root asks what compositing needs in at most two rounds, and composites
/// over a geometry that holds no voxels. The frame is the single node's.
#[test]
fn the_image_protocol_over_encoded_parts_gives_the_single_node_frame() {
    let vol = volume();
    let cam = cameras(&vol)[1];
    let geometry = Volume::geometry_only(vol.dims, vol.spacing).unwrap();
    for h in [DepthHeuristic::EntryExitMean, DepthHeuristic::Threshold, DepthHeuristic::Midpoint] {
        let s = RenderSettings { heuristic: h, ..Default::default() };
        let lut = s.lut(&TransferFunction::from_spec("iso:0.3").unwrap());
        let tree = KdTree::build(vol.dims, 3, &|r| r.iter().map(|a| a.len() as u64).product()).unwrap();
        let data: Vec<Volume> = tree
            .bricks
            .iter()
            .map(|b| {
                let mut v = crop(&vol, &b.held);
                v.set_value_range(vol.value_range);
                v
            })
            .collect();
        let casters = reference_casters(&geometry, &tree, &data, &lut, &s);
        let order = tree.front_to_back(sortlast::eye_voxel(&geometry, &cam));
        // Every brick's parts stop at early termination.
        let parts: Vec<Vec<sortlast::Partial>> = casters
            .iter()
            .map(|c| {
                let mut wire = vec![];
                c.partials(&cam).iter().for_each(|p| p.encode(&mut wire));
                wire.chunks_exact(sortlast::PARTIAL_FLOATS).map(sortlast::Partial::decode).collect()
            })
            .collect();
        // A ray that ends in a brick behind others, which add nothing to it: its part is the
        // answer, and it is not asked again.
        let behind_alone = (0..parts[0].len())
            .filter(|&i| {
                let first = order.iter().position(|&b| parts[b][i].rgba[3] > 0.0);
                first.is_some_and(|k| k > 0 && parts[order[k]][i].terminated)
            })
            .count();
        assert!(behind_alone > 0, "{h:?}: no ray ended in a brick behind, so those stops went untested");
        let own = parts.iter().flatten().filter(|p| p.own.is_some()).count();
        let thresholds = matches!(h, DepthHeuristic::EntryExitMean | DepthHeuristic::Threshold);
        assert_eq!(own > 0, thresholds, "{h:?}: {own} parts bring their own crossing");
        let sent = parts.clone();
        let parts: Vec<sortlast::Parts> = parts.into_iter().map(sortlast::Parts::dense).collect();
        let mut c = sortlast::Compositor::new(&geometry, &cam, &s, order.clone(), parts);
        let mut rounds = 0;
        loop {
            let asked = c.next();
            if asked.iter().all(|q| q.is_empty()) {
                break;
            }
            rounds += 1;
            assert!(rounds <= 2, "{h:?}: more than two rounds of asks");
            for (b, q) in asked.iter().enumerate() {
                let from_zero = q.iter().filter(|q| q.2.is_nan() && q.1 == 0.0).count();
                assert_eq!(from_zero, 0, "{h:?}: brick {b}'s parts stopped from 0 already, yet it was asked to");
                let answered = |&&(i, a, t): &&sortlast::Ask| {
                    a == 0.0 && sent[b][i as usize].own.is_some_and(|o| o.crossing(t).is_some())
                };
                let known = q.iter().filter(answered).count();
                assert_eq!(known, 0, "{h:?}: brick {b} asked for {known} crossings its parts brought");
            }
            for (b, q) in asked.iter().enumerate() {
                c.insert(b, q, &casters[b].answer(&cam, q));
            }
        }
        assert!(rounds >= 1, "{h:?}: an opaque TF terminates rays early, so something is asked");
        let got = c.finish().frame;
        let want = Reference::new(&vol, &lut, &s).render(&cam).frame;
        assert!(got.color == want.color, "{h:?}: color");
        let px = want.color.len() / 4;
        assert!((0..px).all(|i| got.depth.code(i) == want.depth.code(i)), "{h:?}: depth");
    }
}
