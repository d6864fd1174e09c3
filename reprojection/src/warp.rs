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
