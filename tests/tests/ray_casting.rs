//! The reference ray caster against physics and geometry it must get right.

use glam::{DMat4, DVec3};
use render_backend::builtin;
use render_backend::raycast::{intersect_box, Reference};
use render_backend::{Compositing, RenderSettings, TransferFunction, Volume, VoxelData};
use reprojection::warp::unproject_pixel;
use reprojection::{Camera, DepthHeuristic, Viewport};
use voxwarp_tests::constant_tf;

fn camera_looking(eye: DVec3, center: DVec3, up: DVec3, w: u32, h: u32, near: f64, far: f64) -> Camera {
    let vp = Viewport::new(w, h);
    Camera {
        view: reprojection::camera::look_at(eye, center, up),
        proj: reprojection::camera::perspective(40f64.to_radians(), vp.aspect(), near, far),
        viewport: vp,
    }
}

fn constant_volume(dims: [usize; 3]) -> Volume {
    Volume::new("test", "constant", dims, [1.0; 3], VoxelData::U8(vec![200; dims.iter().product()])).unwrap()
}

/// Emission–absorption: a slab of constant extinction τ and thickness L has opacity 1 − e^{−τL}.
/// The TF's α₀ = 1 − e^{−τΔs₀} is per voxel; with opacity correction every step Δs gives the
/// same answer, because L/Δs is a whole number of samples here. Tolerance 2e-5: f32 rounding
/// over at most 128 compositing steps and one powf per LUT entry.
#[test]
fn constant_slab_matches_beer_lambert_at_every_step() {
    let vol = constant_volume([8, 8, 32]); // extent (0.25, 0.25, 1): L = 1, Δs₀ = 1/32
    let tau_l = 1.5f64;
    let tau = tau_l / 1.0;
    let alpha0 = 1.0 - (-tau * vol.unit_step()).exp();
    let tf = constant_tf(alpha0 as f32);
    let expected = 1.0 - (-tau_l).exp();
    let mut seen = Vec::new();
    for step in [0.25f32, 0.5, 1.0, 2.0, 4.0] {
        let settings =
            RenderSettings { step_voxels: step, heuristic: DepthHeuristic::Entry, ..RenderSettings::default() };
        let lut = settings.lut(&tf);
        let rc = Reference::new(&vol, &lut, &settings);
        let r = rc.trace(DVec3::new(0.0, 0.0, 3.0), DVec3::new(0.0, 0.0, -1.0));
        assert!(r.hit);
        assert_eq!(r.samples as f32, 32.0 / step, "step {step}");
        let a = r.rgba[3] as f64;
        assert!((a - expected).abs() < 2e-5, "step {step}: opacity {a}, Beer–Lambert {expected}");
        seen.push(a);
    }
    // And without correction the answer would depend on the step: the test can tell.
    let uncorrected = 1.0 - (1.0 - alpha0).powf(8.0);
    assert!((uncorrected - expected).abs() > 0.1);
    // Through a whole frame: the centre pixel of an odd-sized image looks straight down the axis.
    let settings = RenderSettings::default();
    let lut = settings.lut(&tf);
    let cam = camera_looking(DVec3::new(0.0, 0.0, 3.0), DVec3::ZERO, DVec3::Y, 5, 5, 0.1, 10.0);
    let frame = Reference::new(&vol, &lut, &settings).render(&cam).frame;
    let centre = (2 * 5 + 2) * 4 + 3;
    assert!((frame.color[centre] as f64 - expected * 255.0).abs() <= 0.5 + 255.0 * 2e-5);
    assert!(seen.windows(2).all(|w| (w[0] - w[1]).abs() < 4e-5));
}

/// Pre-integration covers the ray's whole length: a constant slab gets Beer–Lambert's opacity at
/// any step, including steps that don't divide its thickness, where sampling alone is off by up
/// to half a step of thickness. Tolerance 5e-5: f32 rounding over ≤ 140 pieces, one sqrt and one
/// powf; sampling at the same steps errs by ≥ 1e-3 (asserted, so the test can tell).
#[test]
fn preintegrated_slab_has_the_analytic_opacity_at_any_step() {
    let vol = constant_volume([8, 8, 32]); // L = 1 = 32 Δs₀
    let tau_l = 1.5f64;
    let alpha0 = 1.0 - (-tau_l * vol.unit_step()).exp();
    let tf = constant_tf(alpha0 as f32);
    let expected = 1.0 - (-tau_l).exp();
    let mut sampled_worst = 0f64;
    for step in [0.23f32, 0.5, 0.7, 1.0, 1.3, 2.9, 5.0, 11.0] {
        let trace = |pre: bool| {
            let settings = RenderSettings {
                step_voxels: step,
                preintegrated: pre,
                heuristic: DepthHeuristic::Entry,
                ..RenderSettings::default()
            };
            let lut = settings.lut(&tf);
            assert_eq!(lut.pairs.is_some(), pre);
            Reference::new(&vol, &lut, &settings).trace(DVec3::new(0.01, 0.02, 3.0), DVec3::new(0.0, 0.0, -1.0))
        };
        let a = trace(true).rgba[3] as f64;
        assert!((a - expected).abs() < 5e-5, "step {step}: pre-integrated opacity {a}, Beer–Lambert {expected}");
        sampled_worst = sampled_worst.max((trace(false).rgba[3] as f64 - expected).abs());
    }
    assert!(sampled_worst > 1e-3, "sampling alone was exact too ({sampled_worst}): the test can't tell");
}

/// The pair table integrates between its bins: a segment that crosses a thin opaque band gets the
/// band's opacity even when neither end sample lies in it. Sampling with the same long step
/// misses it. (An iso TF at 0.5, ±0.02, and a ramp from 0.3 to 0.7 along the ray.)
#[test]
fn a_long_preintegrated_step_does_not_miss_a_thin_surface() {
    let tf = TransferFunction::from_spec("iso:0.5").unwrap();
    let settings = RenderSettings { step_voxels: 8.0, preintegrated: true, ..RenderSettings::default() };
    let lut = settings.lut(&tf);
    let pairs = lut.pairs.as_ref().unwrap();
    let across = pairs.lookup(0.3, 0.7)[3];
    assert!(across > 0.999, "across the surface: α {across}");
    assert_eq!(pairs.lookup(0.3, 0.45)[3], 0.0, "short of the surface");
    assert_eq!(lut.lookup(0.3)[3] + lut.lookup(0.7)[3] - 1.0, 0.0, "the ends: 0 and 1");
    // Symmetric in colour and opacity for a TF that is the same seen from both sides.
    let c = TransferFunction::from_spec("gray").unwrap();
    let gl = RenderSettings { preintegrated: true, ..RenderSettings::default() }.lut(&c);
    let p = gl.pairs.as_ref().unwrap();
    assert!((p.lookup(0.2, 0.9)[3] - p.lookup(0.9, 0.2)[3]).abs() < 1e-6);
    // Front-heavy: going from bright to dark, the bright end is seen first.
    assert!(p.lookup(0.9, 0.2)[0] > p.lookup(0.2, 0.9)[0]);
}

/// A segment's colour sits where its value crosses the isosurface, wherever the samples fall
/// (`PairTable::at`). The iso TF ramps from 0.48 to 0.52: for a segment f → b the opacity comes
/// from the fraction of it between those values' positions, give or take the table's bins (one
/// entry of 256 each side, and one of the 2|b − f|·255 + 1 sub-steps).
#[test]
fn a_preintegrated_piece_sits_where_the_value_crosses_the_surface() {
    let tf = TransferFunction::from_spec("iso:0.5").unwrap();
    let settings = RenderSettings { step_voxels: 2.0, preintegrated: true, ..RenderSettings::default() };
    let lut = settings.lut(&tf);
    let pairs = lut.pairs.as_ref().unwrap();
    for (f, b) in [(0.3, 0.7), (0.4, 0.7), (0.1, 0.55), (0.45, 0.9), (0.8, 0.3), (0.6, 0.2)] {
        let w = pairs.lookup_at(f, b);
        let at = |v: f32| (v - f) / (b - f);
        let (lo, hi) = if b > f { (at(0.48), at(0.52)) } else { (0.0, 0.0) };
        let slack = 2.0 / 255.0 / (b - f).abs() + 0.01;
        println!("{f} → {b}: at {w:.3}, expected [{lo:.3}, {hi:.3}] ± {slack:.3}");
        assert!(w >= lo - slack && w <= hi + slack, "{f} → {b}: at {w}, not in [{lo}, {hi}] ± {slack}");
    }
    // Transparent segments sit in the middle; constant opaque ones at the front (within one
    // bin's blend with the segments beside the diagonal).
    assert_eq!(pairs.lookup_at(0.1, 0.3), 0.5);
    assert!(pairs.lookup_at(0.9, 0.9) < 0.02, "{}", pairs.lookup_at(0.9, 0.9));
    // A constant translucent value: 1/σ − 1/(e^σ − 1) of the step, σ = −ln(1 − α).
    let gray = RenderSettings { preintegrated: true, ..RenderSettings::default() }
        .lut(&TransferFunction::from_spec("gray").unwrap());
    let v = 128.0 / 255.0;
    let sigma = -(1.0 - gray.pairs.as_ref().unwrap().lookup(v, v)[3] as f64).ln();
    let want = 1.0 / sigma - 1.0 / sigma.exp_m1();
    let got = gray.pairs.as_ref().unwrap().lookup_at(v, v) as f64;
    assert!(sigma > 0.05 && (got - want).abs() < 1e-5, "σ {sigma}: at {got}, analytic {want}");
}

/// On the real MRI, shaded, at one voxel per step: pre-integrated pieces lit where their colour
/// comes from are closer to a step-1/16 render than samples are. Measured at 240×135: +6.0 dB
/// (sampled 31.7, pre-integrated 37.8). Lit at each piece's back sample instead, as before, the
/// pieces were 2.9 dB *worse* than samples (at 480×270), so a 3 dB margin separates the two.
#[test]
fn preintegration_lights_brainsmall_closer_to_the_supersampled_render() {
    let Some(_) = voxwarp_tests::brainsmall() else { return };
    let vol = render_backend::io::load("brainsmall", &Default::default()).unwrap();
    let tf = TransferFunction::for_volume("iso:0.25", &vol).unwrap();
    let cam = Camera::orbit(vol.bounding_radius(), 30.0, 15.0, 0.0, 0.8, 45.0, Viewport::new(240, 135));
    let render = |step_voxels: f32, preintegrated: bool| {
        let s = RenderSettings {
            step_voxels,
            preintegrated,
            shading: Some(Default::default()),
            ..RenderSettings::default()
        };
        Reference::new(&vol, &s.lut(&tf), &s).render(&cam).frame.color
    };
    let truth = render(1.0 / 16.0, false);
    let sampled = reprojection::metrics::psnr(&render(1.0, false), &truth);
    let pre = reprojection::metrics::psnr(&render(1.0, true), &truth);
    println!("against step 1/16: sampled {sampled:.2} dB, pre-integrated {pre:.2} dB");
    assert!(pre >= sampled + 3.0, "pre-integrated {pre:.2} dB, sampled {sampled:.2} dB");
}

/// Depth points of `entry` and `threshold` on builtin:sphere reconstruct the analytic surface.
/// Allowed radial error per pixel: half the world-space length of one depth quantization step
/// there (measured by unprojecting the neighbouring code), plus one sampling step, plus 0.1 voxel
/// for where the iso step starts.
#[test]
fn sphere_depth_reconstructs_the_surface() {
    let n = 64;
    let vol = builtin::sphere(n);
    let r_true = builtin::SPHERE_RADIUS * 0.5; // [−1, 1] maps onto the unit box
    let tf = TransferFunction::from_spec("iso").unwrap();
    for (h, yaw) in [(DepthHeuristic::Entry, 0.0), (DepthHeuristic::Threshold, 35.0), (DepthHeuristic::Entry, 200.0)] {
        let settings = RenderSettings { heuristic: h, ..RenderSettings::default() };
        let lut = settings.lut(&tf);
        let cam = Camera::orbit(vol.bounding_radius(), yaw, 15.0, 0.0, 1.0, 45.0, Viewport::new(96, 72));
        let frame = Reference::new(&vol, &lut, &settings).render(&cam).frame;
        let dt = settings.step(&vol) as f64;
        let voxel = 1.0 / n as f64;
        let mut checked = 0;
        for row in 0..frame.height {
            for col in 0..frame.width {
                let i = (row * frame.width + col) as usize;
                let Some(p) = unproject_pixel(&frame, col, row) else {
                    continue;
                };
                let q = frame.depth.code(i);
                let mut next = frame.clone();
                next.depth.set_code(i, if q < 255 { q + 1 } else { q - 1 });
                let step_len = (unproject_pixel(&next, col, row).unwrap() - p).length();
                let err = p.length() - r_true;
                let tol = 0.5 * step_len + dt + 0.1 * voxel + 1e-9;
                assert!(err.abs() <= tol, "{h} pixel ({col},{row}): radial error {err:.5} > {tol:.5}");
                checked += 1;
            }
        }
        assert!(checked > 500, "{h}: only {checked} pixels with depth");
    }
}

/// On nested translucent shells: entry ≤ midpoint ≤ exit per pixel, and the thresholds lie
/// between entry and exit.
#[test]
fn nested_spheres_order_the_heuristics() {
    let vol = builtin::nested_spheres(64);
    let tf = TransferFunction::from_spec("gray").unwrap();
    let cam = Camera::orbit(vol.bounding_radius(), 10.0, 5.0, 0.0, 0.6, 45.0, Viewport::new(64, 48));
    let depth_of = |h: DepthHeuristic| {
        let settings = RenderSettings { heuristic: h, ..RenderSettings::default() };
        let lut = settings.lut(&tf);
        Reference::new(&vol, &lut, &settings).render(&cam).frame.depth
    };
    let [entry, mid, exit, thr, rel, mean] = [
        DepthHeuristic::Entry,
        DepthHeuristic::Midpoint,
        DepthHeuristic::Exit,
        DepthHeuristic::Threshold,
        DepthHeuristic::RelativeThreshold,
        DepthHeuristic::EntryExitMean,
    ]
    .map(depth_of);
    let (mut n, mut spread) = (0, 0u64);
    for i in 0..entry.len() {
        let (e, m, x) = (entry.code(i), mid.code(i), exit.code(i));
        if e == 0 {
            assert!(m == 0 && x == 0, "pixel {i}: holes must agree across heuristics");
            continue;
        }
        assert!(e <= m && m <= x, "pixel {i}: entry {e}, midpoint {m}, exit {x}");
        for (name, c) in [("threshold", thr.code(i)), ("relative", rel.code(i)), ("entry-exit-mean", mean.code(i))] {
            assert!(e <= c && c <= x, "pixel {i}: {name} {c} outside [{e}, {x}]");
        }
        n += 1;
        spread += (x - e) as u64;
    }
    assert!(n > 1000, "only {n} pixels with depth");
    // Rays through the shells cross several of them: exit lies well behind entry on average.
    assert!(spread as f64 / n as f64 > 20.0, "mean entry–exit spread {} codes", spread as f64 / n as f64);
}

#[test]
fn box_intersection_handles_parallel_rays_and_origins_on_faces() {
    let (lo, hi) = (DVec3::splat(-0.5), DVec3::splat(0.5));
    // Parallel to the x and y faces, origin on the x = 0.5 face plane: inside the slab, so a hit.
    let (t0, t1) = intersect_box(DVec3::new(0.5, 0.0, 3.0), DVec3::NEG_Z, lo, hi).unwrap();
    assert_eq!((t0, t1), (2.5, 3.5));
    // Parallel and just outside: a miss, no NaN.
    assert!(intersect_box(DVec3::new(0.5000001, 0.0, 3.0), DVec3::NEG_Z, lo, hi).is_none());
    // Origin on a face, pointing in.
    let (t0, t1) = intersect_box(DVec3::new(-0.5, 0.1, 0.1), DVec3::X, lo, hi).unwrap();
    assert_eq!((t0, t1), (0.0, 1.0));
    // Origin inside: starts at the origin.
    let (t0, _) = intersect_box(DVec3::ZERO, DVec3::new(1.0, 1.0, 1.0).normalize(), lo, hi).unwrap();
    assert_eq!(t0, 0.0);
    // Pointing away.
    assert!(intersect_box(DVec3::new(0.0, 0.0, 2.0), DVec3::Z, lo, hi).is_none());
}

/// Chord length of a ray through the unit box, computed independently of the ray caster.
fn chord(o: DVec3, d: DVec3) -> f64 {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for a in 0..3 {
        if d[a].abs() < 1e-300 {
            if o[a].abs() > 0.5 {
                return 0.0;
            }
        } else {
            let (ta, tb) = ((-0.5 - o[a]) / d[a], (0.5 - o[a]) / d[a]);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    (t1 - t0).max(0.0)
}

/// Axis-aligned views (rays parallel to faces) and cameras inside the volume: no NaN, and every
/// pixel whose ray runs at least one step through the box is opaque and has depth.
#[test]
fn axis_aligned_and_inside_cameras_leave_no_missing_pixels() {
    let vol = builtin::gradient(32);
    let tf = constant_tf(1.0);
    let settings = RenderSettings { heuristic: DepthHeuristic::Entry, ..RenderSettings::default() };
    let lut = settings.lut(&tf);
    let rc = Reference::new(&vol, &lut, &settings);
    let dt = settings.step(&vol) as f64;
    let views = [
        (DVec3::new(0.0, 0.0, 2.5), DVec3::ZERO, DVec3::Y),
        (DVec3::new(2.5, 0.0, 0.0), DVec3::ZERO, DVec3::Y),
        (DVec3::new(0.0, 2.5, 0.0), DVec3::ZERO, DVec3::Z),
        (DVec3::new(0.5, 0.5, 2.5), DVec3::new(0.5, 0.5, 0.0), DVec3::Y), // eye on two face planes
        (DVec3::new(0.1, 0.05, 0.2), DVec3::ZERO, DVec3::Y),              // inside
        (DVec3::new(0.49, -0.49, 0.49), DVec3::new(-1.0, 1.0, -1.0), DVec3::Y), // inside, at a corner
    ];
    for (eye, center, up) in views {
        let cam = camera_looking(eye, center, up, 41, 31, 0.01, 10.0);
        let out = rc.render(&cam);
        let frame = &out.frame;
        let inv = cam.view_proj().inverse();
        let inside = eye.abs().max_element() < 0.5;
        if inside {
            assert_eq!(frame.depth_range.near, 0.0, "camera inside: a_near touches the near plane");
        }
        for row in 0..frame.height {
            for col in 0..frame.width {
                let i = (row * frame.width + col) as usize;
                let (o, d) = cam.ray_through(&inv, cam.viewport.pixel_center(col, row));
                let long_enough = chord(o, d) >= dt;
                if long_enough || inside {
                    assert_eq!(frame.color[i * 4 + 3], 255, "eye {eye}: pixel ({col},{row}) not opaque");
                    assert!(!frame.depth.is_hole(i), "eye {eye}: pixel ({col},{row}) has no depth");
                }
            }
        }
        assert!(frame.depth_range.near.is_finite() && frame.depth_range.far.is_finite());
        assert!(out.stats.covered_pixels > 0);
    }
}

#[test]
fn mip_takes_the_maximum_and_its_position() {
    let vol = builtin::sphere(32);
    let tf = TransferFunction::from_spec("gray").unwrap();
    let settings = RenderSettings { compositing: Compositing::Mip, ..RenderSettings::default() };
    let lut = settings.lut(&tf);
    let r = Reference::new(&vol, &lut, &settings).trace(DVec3::new(0.0, 0.0, 3.0), DVec3::NEG_Z);
    // The ball's interior is 1: gray maps it to white at α = 0.6 (premultiplied).
    assert!((r.rgba[3] - 0.6).abs() < 1e-3 && (r.rgba[0] - 0.6).abs() < 1e-3, "{:?}", r.rgba);
    let t = r.depth_t.unwrap() as f64;
    assert!(3.0 - t <= builtin::SPHERE_RADIUS * 0.5 + 1e-3, "max found outside the ball at t = {t}");
    let _ = DMat4::IDENTITY;
}

/// A noisy linear ramp along x whose isosurface is the plane x = n/2: value 0.2 + 0.6·x/(n − 1)
/// plus uniform noise of ±`noise` per voxel (a fixed hash, so the test is the same every run).
fn noisy_ramp(n: usize, noise: f32) -> Volume {
    let mut data = Vec::with_capacity(n * n * n);
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let h = ((i as u32).wrapping_mul(73_856_093) ^ (j as u32).wrapping_mul(19_349_663))
                    ^ (k as u32).wrapping_mul(83_492_791);
                let u = (h.wrapping_mul(2_654_435_761) >> 8) as f32 / (1u32 << 24) as f32 - 0.5;
                data.push(0.2 + 0.6 * i as f32 / (n - 1) as f32 + 2.0 * noise * u);
            }
        }
    }
    Volume::new("ramp", "noisy ramp", [n; 3], [1.0; 3], VoxelData::F32(data)).unwrap()
}

/// Mean angle (degrees) between the deferred normals of rays cast along +x and the plane's
/// normal, over a 16×16 grid of rays away from the box's sides.
fn mean_normal_error(vol: &Volume, gradient: render_backend::raycast::Gradient) -> f64 {
    let settings = RenderSettings {
        shading: Some(Default::default()),
        lighting: render_backend::Lighting::Display,
        gradient,
        heuristic: DepthHeuristic::Entry,
        ..RenderSettings::default()
    };
    let tf = TransferFunction::from_spec("iso:0.5").unwrap();
    let lut = settings.lut(&tf);
    let rc = Reference::new(vol, &lut, &settings);
    let (lo, hi) = (vol.box_min(), vol.box_max());
    let mut sum = 0.0;
    for a in 0..16 {
        for b in 0..16 {
            let f = |t: usize, lo: f64, hi: f64| lo + (hi - lo) * (0.25 + 0.5 * t as f64 / 15.0);
            let o = DVec3::new(lo.x - 1.0, f(a, lo.y, hi.y), f(b, lo.z, hi.z));
            let r = rc.trace(o, DVec3::X);
            let n = glam::Vec3::from(r.normal);
            assert!(r.rgba[3] > 0.9 && n.length() > 0.5, "ray {a},{b} met the plane with a normal");
            sum += (n.x.abs() / n.length()).min(1.0).acos().to_degrees() as f64;
        }
    }
    sum / 256.0
}

/// The smooth gradient (`Gradient::Smooth`, the cube's 8 corners ±1 voxel) against central
/// differences, on the normal of a plane. On a linear field both are exact (within 0.5°: f32
/// samples and sums; the ray's normal is not quantized here). With independent per-voxel noise
/// of variance σ² a central difference has variance σ²/2 per axis, while the smooth estimate
/// averages four differences of the same 2-voxel span: σ²/8, a quarter, so its normals scatter
/// about half as far.
/// The bound, 0.7× central's mean angle, leaves room for trilinear interpolation correlating
/// the samples between voxels (measured: 16.4° against 9.0°, 0.55×; printed with `--nocapture`).
#[test]
fn the_smooth_gradient_is_exact_on_a_plane_and_steadier_under_noise() {
    use render_backend::raycast::Gradient;
    let clean = noisy_ramp(40, 0.0);
    for g in [Gradient::Central, Gradient::Smooth] {
        let e = mean_normal_error(&clean, g);
        assert!(e < 0.5, "{g:?} on a linear field: mean normal error {e:.3}°");
    }
    let noisy = noisy_ramp(40, 0.02);
    let (central, smooth) = (mean_normal_error(&noisy, Gradient::Central), mean_normal_error(&noisy, Gradient::Smooth));
    println!("mean normal error on the noisy plane: central {central:.2}°, smooth {smooth:.2}°");
    assert!(central > 2.0, "the noise tilts central differences' normals (mean {central:.2}°)");
    assert!(smooth < 0.7 * central, "smooth {smooth:.2}° against central {central:.2}° ({:.2}×)", smooth / central);
}
