//! Two-frame hole filling (post-rendering 3D warping, Mark et al. 1997) on the builtin occluder:
//! a block in front of a wall. Warped to a pose between two frames, the newest alone leaves the
//! wall the block hid as a hole; with the older frame in the same depth test, that wall is there,
//! in its true color.

use render_backend::builtin;
use render_backend::raycast::Reference;
use render_backend::{RenderSettings, TransferFunction};
use reprojection::reproject::{Image, Method, Reprojector};
use reprojection::{Camera, DepthHeuristic, DepthPrecision, Frame25D, Viewport};

fn camera(yaw: f64) -> Camera {
    Camera::orbit(0.866, yaw, 0.0, 0.0, 0.7, 45.0, Viewport::new(240, 160))
}

fn render(yaw: f64) -> Frame25D {
    let vol = builtin::occluder(64);
    let tf = TransferFunction::from_spec("iso:0.5").unwrap();
    let s = RenderSettings {
        heuristic: DepthHeuristic::Entry,
        depth_precision: DepthPrecision::Bits16,
        ..RenderSettings::default()
    };
    Reference::new(&vol, &s.lut(&tf), &s).render(&camera(yaw)).frame
}

/// Holes of `img` inside what the ground truth covers: pixels whose 5×5 neighbourhood the
/// truth covers entirely (so not the scene's outer silhouette, nor the image border).
fn disoccluded(img: &Image, truth: &Frame25D) -> Vec<usize> {
    let (w, h) = (truth.width as usize, truth.height as usize);
    let covered = |x: usize, y: usize| !truth.depth.is_hole(y * w + x);
    (0..w * h)
        .filter(|&i| {
            let (x, y) = (i % w, i / w);
            let inside = x > 2 && y > 2 && x + 3 < w && y + 3 < h;
            inside && img.hole[i] && (y - 2..=y + 2).all(|yy| (x - 2..=x + 2).all(|xx| covered(xx, yy)))
        })
        .collect()
}

/// The block uncovers wall when the eye moves 8° away from the newest frame toward an older
/// one rendered 16° away. Bounds: with one frame at least 150 such pixels are holes (measured
/// several hundred); with two, at least 97 % of them are filled for the mesh (the older frame's
/// points fill all but cracks; 90 % with points, whose newest frame cracks too). With the
/// mesh, the filled pixels are the wall's color: within 16 of 255 per channel of the truth and
/// 6 on average (measured 12 and ~5: the wall's front face is composited from samples at
/// another phase along the older view's rays, the render's own view-dependence). Where the
/// newest covered, at most 1 % of pixels change (it wins ties), and not for the worse.
#[test]
fn the_older_frame_fills_the_disocclusion_with_the_true_color() {
    let (newest, older, target) = (render(0.0), render(-16.0), camera(-8.0));
    let truth = render(-8.0);
    let mut rp = Reprojector::new();
    for method in Method::ALL {
        let one = rp.reproject(&newest, &target, method).clone();
        let holes = disoccluded(&one, &truth);
        assert!(holes.len() >= 150, "{method}: only {} disoccluded pixels with one frame", holes.len());
        let two = rp.reproject_all(&[&newest, &older], &target, method).clone();
        let filled: Vec<usize> = holes.iter().copied().filter(|&i| !two.hole[i]).collect();
        // Points also crack where the pixel pitch changes, in both frames.
        let want = if method == Method::Mesh { 97 } else { 90 };
        assert!(filled.len() * 100 >= holes.len() * want, "{method}: {} of {} filled", filled.len(), holes.len());
        let off = |i: usize| (0..3).map(|k| (two.color[i * 4 + k] as i32 - truth.color[i * 4 + k] as i32).abs()).max();
        let worst = filled.iter().map(|&i| off(i).unwrap()).max().unwrap_or(0);
        let mean = filled.iter().map(|&i| off(i).unwrap() as f64).sum::<f64>() / filled.len() as f64;
        eprintln!("{method}: {} holes, {} filled, mean {mean:.1}, worst {worst}", holes.len(), filled.len());
        if method == Method::Points {
            // Through the newest's cracks the older frame's farther points show too: colors
            // are judged with the mesh, the display's default.
            continue;
        }
        assert!(mean <= 6.0 && worst <= 16, "{method}: mean {mean:.1}, worst {worst} of 255");
        // Where the newest covered, the older frame wins only where it is clearly nearer: at
        // most 1 % of those pixels change, and the mean error against the truth does not grow.
        let kept: Vec<usize> = (0..one.hole.len()).filter(|&i| !one.hole[i]).collect();
        let err = |img: &Image, i: usize| {
            (0..3).map(|k| (img.color[i * 4 + k] as f64 - truth.color[i * 4 + k] as f64).abs()).sum::<f64>()
        };
        let changed = kept.iter().filter(|&&i| two.color[i * 4..i * 4 + 4] != one.color[i * 4..i * 4 + 4]).count();
        let (e1, e2) =
            (kept.iter().map(|&i| err(&one, i)).sum::<f64>(), kept.iter().map(|&i| err(&two, i)).sum::<f64>());
        assert!(kept.iter().all(|&i| !two.hole[i]));
        assert!(changed * 100 <= kept.len(), "{method}: {changed} of {} covered pixels changed", kept.len());
        assert!(e2 <= e1 * 1.01, "{method}: error over covered pixels {e1} → {e2}");
    }
}
