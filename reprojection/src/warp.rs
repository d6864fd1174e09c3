//! The warp chain of thesis 6.2.2, W = MV⁻¹ · PR⁻¹ · D⁻¹ · V⁻¹.
//!
//! A source pixel enters the chain as `(x_win, y_win, d, 1)`: its window position (pixel centre)
//! and its *normalized* depth `d = (q − 1) / (2^bits − 2)` (see [`crate::frame`]). Then
//! - `V⁻¹` ([`inverse_viewport`]) maps window x, y to NDC; with wgpu's 0..1 depth its z row is
//!   `[0, 0, 1, 0]`, so it leaves z alone;
//! - `D⁻¹` ([`inverse_depth_range`]) maps `d` to window z = a_near + d·(a_far − a_near), which is
//!   NDC z. Because V⁻¹ does not touch z and D⁻¹ touches only z, the two commute here;
//! - `PR⁻¹` maps NDC to eye space (homogeneous), `MV⁻¹` eye space to object space.
//!
//! So a quantized sample `q` reaches clip space of the source view as
//! `(x_ndc, y_ndc, a_near + (q − 1)/(2^bits − 2) · (a_far − a_near), 1)`, a point of NDC with w = 1.
//!
//! Everything is composed in f64 — the chain multiplies a matrix by nearly its inverse, and far
//! from the origin (1e4 units) f32 would cancel catastrophically — and handed on as one f32
//! matrix, [`WarpMatrix`].

use crate::camera::{Camera, Viewport};
use crate::frame::{DepthRange, Frame25D};
use glam::{DMat4, DVec4, Mat4, Vec4};

/// V⁻¹: window → NDC, x_ndc = 2(x_win − l)/w − 1, with the wgpu z row [0, 0, 1, 0].
pub fn inverse_viewport(vp: &Viewport) -> DMat4 {
    DMat4::from_cols(
        DVec4::new(2.0 / vp.w, 0.0, 0.0, 0.0),
        DVec4::new(0.0, 2.0 / vp.h, 0.0, 0.0),
        DVec4::new(0.0, 0.0, 1.0, 0.0),
        DVec4::new(-2.0 * vp.l / vp.w - 1.0, -2.0 * vp.b / vp.h - 1.0, 0.0, 1.0),
    )
}

/// The viewport transform V (NDC → window), the exact inverse of [`inverse_viewport`].
pub fn viewport(vp: &Viewport) -> DMat4 {
    DMat4::from_cols(
        DVec4::new(vp.w / 2.0, 0.0, 0.0, 0.0),
        DVec4::new(0.0, vp.h / 2.0, 0.0, 0.0),
        DVec4::new(0.0, 0.0, 1.0, 0.0),
        DVec4::new(vp.l + vp.w / 2.0, vp.b + vp.h / 2.0, 0.0, 1.0),
    )
}

/// D⁻¹: normalized depth d ∈ [0, 1] → window z = a_near + d·(a_far − a_near).
pub fn inverse_depth_range(range: &DepthRange) -> DMat4 {
    DMat4::from_cols(
        DVec4::X,
        DVec4::Y,
        DVec4::new(0.0, 0.0, range.far - range.near, 0.0),
        DVec4::new(0.0, 0.0, range.near, 1.0),
    )
}

pub fn inverse_projection(proj: &DMat4) -> DMat4 {
    proj.inverse()
}

pub fn inverse_model_view(view: &DMat4) -> DMat4 {
    view.inverse()
}

/// W = MV⁻¹ · PR⁻¹ · D⁻¹ · V⁻¹ of the view a frame was rendered for: (x_win, y_win, d, 1) →
/// homogeneous object space.
pub fn unwarp(view: &DMat4, proj: &DMat4, viewport: &Viewport, range: &DepthRange) -> DMat4 {
    inverse_model_view(view) * inverse_projection(proj) * inverse_depth_range(range) * inverse_viewport(viewport)
}

/// How far [`DiscontinuityTest::for_target`] widens τ for a source coarser than its target: the
/// server's rate control goes down to a quarter of the resolution.
pub const MAX_COARSE_SCALE: f64 = 4.0;

/// How many times a pixel of `source` is wider than one of `target`, in angle (the larger of
/// x and y), from 1 (the same pitch, or a coarser target) to [`MAX_COARSE_SCALE`].
pub fn coarseness(source: &Camera, target: &Camera) -> f64 {
    let k = pitch_ratio(source, target);
    if k.is_finite() {
        k.clamp(1.0, MAX_COARSE_SCALE)
    } else {
        1.0
    }
}

fn pitch_ratio(source: &Camera, target: &Camera) -> f64 {
    let pitch = |c: &Camera| {
        let ([l, r, b, t], _, _) = c.frustum();
        ((r - l) / c.viewport.w).max((t - b) / c.viewport.h)
    };
    pitch(source) / pitch(target)
}

/// For a source finer than its target (a frame rendered denser than the display), the side, in
/// target pixels, of the square a source point covers (¼ at least); 1 at the same pitch or
/// coarser. A point marks a target pixel only when the pixel's centre lies in that square, as a
/// ray through the centre would hit it: so points sample the silhouette at pixel centres, as
/// the mesh does, instead of marking every pixel a point lands in (a denser frame's points
/// drew 2.3× as many pixels past the true silhouette, on `tests/tests/reprojector.rs`'s sphere).
pub fn point_reach(source: &Camera, target: &Camera) -> f32 {
    let k = pitch_ratio(source, target);
    if k.is_finite() && k < 1.0 {
        k.max(0.25) as f32
    } else {
        1.0
    }
}

/// The side, in target pixels, of the square a source point covers: its pixel's footprint,
/// rounded up (1 at the same pitch, within 1 %), so neighbouring squares leave no gap. So a
/// frame the server lowered in resolution (rate control's 0.75, 0.5, 0.35, 0.25) still covers
/// out to its silhouettes, as a nearest-neighbour upscale of it would: rounded to nearest, a
/// 0.75-size frame's 1-pixel points left 44 % of the image as holes.
pub fn point_footprint(source: &Camera, target: &Camera) -> u32 {
    (coarseness(source, target) - 0.01).ceil().max(1.0) as u32
}

/// The mesh's discontinuity test for one source view, in its normalized depth `d`: a quad (or
/// triangle) whose corners span `lo..=hi` is one surface when `k1 · hi − lo ≤ k0`, that is, when
/// its farthest corner is at most `1 + tau` times as far from the source eye (along its axis) as
/// its nearest. A relative jump in eye distance, not a fraction of the depth range, so the test
/// cuts the same triangles whatever range the codes were quantized over (the box's, or the
/// content's, which is 2–3× tighter), and at any scale of the scene.
///
/// Under a perspective projection the inverse eye distance is affine in `d`:
/// `1/z(d) = a − β·d` with `β > 0`. Then `z(hi) ≤ (1 + tau)·z(lo)` is
/// `(1 + tau)·hi − lo ≤ tau·a/β`: one multiply-add per quad, as the old difference test was.
/// A projection without that form (orthographic) keeps the difference test `hi − lo ≤ tau`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DiscontinuityTest {
    pub k0: f32,
    pub k1: f32,
}

impl DiscontinuityTest {
    pub fn new(source: &Camera, range: &DepthRange, tau: f32) -> Self {
        let eye_from_window =
            inverse_projection(&source.proj) * inverse_depth_range(range) * inverse_viewport(&source.viewport);
        let (x, y) = (source.viewport.l + source.viewport.w / 2.0, source.viewport.b + source.viewport.h / 2.0);
        let tau = tau.max(0.0) as f64;
        match inverse_distance(&eye_from_window, x, y) {
            Some((a, b)) => Self { k0: (tau * a / b) as f32, k1: (1.0 + tau) as f32 },
            None => Self { k0: tau as f32, k1: 1.0 },
        }
    }

    /// [`Self::new`] for warping `source` onto `target`. τ bounds the depth change across one
    /// source pixel, and a source pixel `k` times the target's in angle (a frame the server's
    /// rate control lowered in resolution) spans `k` times the change of one sloped surface: so
    /// τ grows by `k`, at most [`MAX_COARSE_SCALE`]×, and a quarter-size frame keeps the slopes
    /// a full-size one keeps (measured in `tests/tests/reprojector.rs`).
    pub fn for_target(source: &Camera, range: &DepthRange, target: &Camera, tau: f32) -> Self {
        Self::new(source, range, tau * coarseness(source, target) as f32)
    }

    /// Whether depths spanning `lo..=hi` (normalized) are one surface.
    #[inline(always)]
    pub fn continuous(&self, lo: f32, hi: f32) -> bool {
        self.k1 * hi - lo <= self.k0
    }
}

/// The inverse distance along the eye's axis of the point `eye_from · (x, y, t, 1)`, as
/// `a − β·t` with `a > 0`, `β > 0` (a perspective projection: depth grows with t); `None` where
/// it is not affine in `t` (orthographic) or not of that sign.
fn inverse_distance(eye_from: &DMat4, x: f64, y: f64) -> Option<(f64, f64)> {
    let q = |t: f64| {
        let e = *eye_from * DVec4::new(x, y, t, 1.0);
        -e.w / e.z
    };
    let (a, b, mid) = (q(0.0), q(0.0) - q(1.0), q(0.5));
    let affine = (mid - (a - b / 2.0)).abs() <= 1e-9 * a.abs().max(1e-300);
    (a.is_finite() && b.is_finite() && a > 0.0 && b > 0.0 && affine).then_some((a, b))
}

/// How a fill frame's points count in the target's depth test (two-frame filling): as if
/// `1 + tau` times as far from the target eye, so the newest frame wins where both hold one
/// surface (their depths differ by the heuristic's view-dependence), and a fill point wins only
/// where it is clearly nearer. A relative distance, like [`DiscontinuityTest`], so it does not
/// depend on the range either frame's codes were quantized over.
///
/// With `1/z = a − β·z_win` in the target's window z (0 at the near plane, 1 at the far),
/// `z_win' = z_win / (1 + tau) + (a/β) · tau / (1 + tau)`. Orthographic: `z_win + tau`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FartherBy {
    pub scale: f32,
    pub offset: f32,
}

impl FartherBy {
    /// The newest frame's points: unchanged.
    pub const NONE: Self = Self { scale: 1.0, offset: 0.0 };

    pub fn new(target: &Camera, tau: f32) -> Self {
        let tau = tau.max(0.0) as f64;
        match inverse_distance(&inverse_projection(&target.proj), 0.0, 0.0) {
            Some((a, b)) => Self { scale: (1.0 / (1.0 + tau)) as f32, offset: (a / b * tau / (1.0 + tau)) as f32 },
            None => Self { scale: 1.0, offset: tau as f32 },
        }
    }

    /// The window z a point at window z `z` counts as.
    #[inline(always)]
    pub fn apply(self, z: f32) -> f32 {
        z * self.scale + self.offset
    }
}

/// The whole chain for one frame and one target eye, in f64.
#[derive(Clone, Copy, Debug)]
pub struct WarpChain {
    /// Source (x_win, y_win, d, 1) → target clip space: PR_t · MV_t · W.
    pub to_clip: DMat4,
    /// Source (x_win, y_win, d, 1) → target window (homogeneous): V_t · PR_t · MV_t · W.
    pub to_window: DMat4,
}

impl WarpChain {
    pub fn new(frame: &Frame25D, target: &Camera) -> Self {
        Self::between(&frame.camera(), &frame.depth_range, target)
    }

    pub fn between(source: &Camera, range: &DepthRange, target: &Camera) -> Self {
        let w = unwarp(&source.view, &source.proj, &source.viewport, range);
        let to_clip = target.proj * target.view * w;
        Self { to_clip, to_window: viewport(&target.viewport) * to_clip }
    }

    /// The f64 reference: target window (x, y, z) of a source sample, `None` behind the eye.
    pub fn apply_f64(&self, x_win: f64, y_win: f64, d: f64) -> Option<[f64; 3]> {
        let p = self.to_window * DVec4::new(x_win, y_win, d, 1.0);
        (p.w > 0.0).then(|| [p.x / p.w, p.y / p.w, p.z / p.w])
    }

    /// The hand-off to drawing code: one f32 matrix to window space.
    pub fn window_matrix(&self) -> WarpMatrix {
        WarpMatrix(self.to_window.as_mat4())
    }

    /// The hand-off to a rasterizer (GPU): one f32 matrix to clip space.
    pub fn clip_matrix(&self) -> WarpMatrix {
        WarpMatrix(self.to_clip.as_mat4())
    }
}

/// One f32 matrix, as the drawing code sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WarpMatrix(pub Mat4);

impl WarpMatrix {
    /// Target (x, y, z) after the perspective divide, `None` behind the eye (w ≤ 0).
    #[inline(always)]
    pub fn apply(&self, x_win: f32, y_win: f32, d: f32) -> Option<[f32; 3]> {
        let p = self.0 * Vec4::new(x_win, y_win, d, 1.0);
        if p.w > 0.0 {
            let inv = 1.0 / p.w;
            Some([p.x * inv, p.y * inv, p.z * inv])
        } else {
            None
        }
    }
}

/// Object-space position of a frame's pixel `(col, row)`, or `None` for a hole: the inverse of what
/// the ray caster stored, in f64.
pub fn unproject_pixel(frame: &Frame25D, col: u32, row: u32) -> Option<glam::DVec3> {
    let i = row as usize * frame.width as usize + col as usize;
    let d = frame.depth.depth(i)?;
    let win = frame.viewport.pixel_center(col, row);
    let w = unwarp(&frame.view, &frame.proj, &frame.viewport, &frame.depth_range);
    let p = w * DVec4::new(win.x, win.y, d, 1.0);
    Some(p.truncate() / p.w)
}
