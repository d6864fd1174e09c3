//! Per-eye reprojection behind one interface, on the CPU or the GPU. A new source is uploaded
//! only when a new frame arrived; a vsync without one warps the same frame to the new pose.

use super::session::{EyeFrame, EyeSource};
use reprojection::gpu::{GpuContext, GpuReprojector};
use reprojection::reproject::{Image, Method, Reprojector};
use reprojection::Camera;

/// What a warp left, for the presenter.
pub enum Warped<'a> {
    /// A CPU image (to upload, or to keep as a sample).
    Image(&'a Image),
    /// A GPU target, sampled by the presenter.
    Texture(&'a wgpu::Texture),
    /// Reprojection off: the frame as it arrived.
    Frame(&'a reprojection::Frame25D),
    /// No source yet.
    Nothing,
}

pub trait EyeReprojector: Send {
    /// Makes `src` this eye's source frame, and `fill` (an older frame, or the other eye's)
    /// the one warped with it into the same depth test; uploads only what changed.
    fn set_source(&mut self, src: &EyeFrame, fill: Option<&EyeFrame>);
    /// Warps the source to `cam` into this eye's own target. `scale` > 1: the display lowered
    /// its internal resolution by that much (`cam`'s viewport is already that small).
    fn warp(&mut self, cam: &Camera, method: Method, scale: u32) -> Warped<'_>;
    /// "cpu" or "gpu".
    fn on(&self) -> &'static str;
    /// Whether the mesh keeps quads that continue their neighbours' slope
    /// ([`reprojection::reproject::Reprojector::slopes`]).
    fn set_mesh_slopes(&mut self, on: bool);
}

/// The mesh's discontinuity threshold on the display: the largest relative jump in source eye
/// distance a triangle may span ([`reprojection::warp::DiscontinuityTest`]; the reprojectors'
/// default is 0.04). Chosen when the test was a fraction of the box's depth range, on
/// brainsmall `iso:0.25` shaded, 640×360, a 1° warp: holes among the truth's covered pixels
/// 2.3 % at 0.04, 1.8 % at 0.08, 1.3 % at 0.16, with rectified PSNR unchanged (21.4 dB) and
/// shown PSNR up 1.2 dB — most holes at 0.04 are cracks in the brain's folds, a few percent
/// apart on one surface. Swept again as a relative jump (`eval latency --only "all levers"
/// --seconds 10`, three interleaved runs each; holes p50, shown PSNR p50): 0.04: 1.6–1.8 %,
/// 18.8–19.0 dB; 0.08: 1.1–1.2 %, 19.2–19.3 dB; 0.16: 0.66–0.72 %, 19.6–20.2 dB; 0.32:
/// 0.49–0.51 %, 19.9–20.2 dB (rectified PSNR 0.2 dB lower). 0.32 would stretch triangles over
/// occlusion edges up to a 32 % jump (an object 24 % nearer than what is behind it), hiding
/// what a fill frame holds there; 0.16 cuts them from a 16 % jump, so it stays.
pub const DISPLAY_DISCONTINUITY: f32 = 0.16;

pub struct CpuEye {
    rp: Reprojector,
    src: Option<EyeFrame>,
    fill: Option<EyeFrame>,
    /// Sources subsampled for a lowered resolution, made once per frame and scale.
    small: [Option<((EyeSource, usize), u32, reprojection::Frame25D)>; 2],
}

impl Default for CpuEye {
    fn default() -> Self {
        let mut rp = Reprojector::new();
        rp.discontinuity = DISPLAY_DISCONTINUITY;
        rp.slopes = true; // the display's default; `set_mesh_slopes` follows --mesh-slopes
        rp.color_only = true; // the display shows color; only holes are counted
        Self { rp, src: None, fill: None, small: [None, None] }
    }
}

impl EyeReprojector for CpuEye {
    fn set_source(&mut self, src: &EyeFrame, fill: Option<&EyeFrame>) {
        self.src = Some(src.clone());
        self.fill = fill.cloned();
    }

    fn warp(&mut self, cam: &Camera, method: Method, scale: u32) -> Warped<'_> {
        let Some(s) = &self.src else { return Warped::Nothing };
        let frames: Vec<&EyeFrame> = std::iter::once(s).chain(self.fill.as_ref()).collect();
        if scale <= 1 {
            let fs: Vec<_> = frames.iter().map(|f| f.frame()).collect();
            return Warped::Image(self.rp.reproject_all(&fs, cam, method));
        }
        for (slot, f) in frames.iter().enumerate() {
            let key = (f.source(), f.index);
            if self.small[slot].as_ref().is_none_or(|(k, sc, _)| (*k, *sc) != (key, scale)) {
                self.small[slot] = Some((key, scale, f.frame().downsample(scale)));
            }
        }
        let fs: Vec<_> = self.small[..frames.len()].iter().map(|s| &s.as_ref().expect("made above").2).collect();
        Warped::Image(self.rp.reproject_all(&fs, cam, method))
    }

    fn on(&self) -> &'static str {
        "cpu"
    }

    fn set_mesh_slopes(&mut self, on: bool) {
        self.rp.slopes = on;
    }
}

/// A GPU eye: its own reprojector (and target), on a device shared with the presenter.
pub struct GpuEye {
    rp: GpuReprojector,
    ctx: GpuContext,
    /// What each source slot holds (0: the newest, 1: the fill frame).
    uploaded: [Option<(EyeSource, usize)>; 2],
}

impl GpuEye {
    pub fn new(ctx: &GpuContext, format: wgpu::TextureFormat) -> Self {
        let mut rp = GpuReprojector::with_format(ctx, format);
        rp.discontinuity = DISPLAY_DISCONTINUITY;
        rp.slopes = true;
        Self { rp, ctx: ctx.clone(), uploaded: [None, None] }
    }

    /// Records the warp into views the caller owns (XR swapchain images).
    pub fn draw_into(
        &mut self,
        enc: &mut wgpu::CommandEncoder,
        color: &wgpu::TextureView,
        depth: Option<&wgpu::TextureView>,
        cam: &Camera,
        method: Method,
    ) {
        self.rp.draw_into(enc, 0, color, depth, cam, method, false);
    }
}

impl EyeReprojector for GpuEye {
    fn set_source(&mut self, src: &EyeFrame, fill: Option<&EyeFrame>) {
        for (slot, f) in std::iter::once(src).chain(fill).enumerate() {
            let key = (f.source(), f.index);
            if self.uploaded[slot] != Some(key) {
                self.rp.upload_slot(slot, f.frame());
                self.uploaded[slot] = Some(key);
            }
        }
        self.rp.set_active(1 + fill.is_some() as usize);
    }

    fn warp(&mut self, cam: &Camera, method: Method, _scale: u32) -> Warped<'_> {
        if self.uploaded[0].is_none() {
            return Warped::Nothing;
        }
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.rp.draw(&mut enc, 0, cam, method);
        self.ctx.queue.submit([enc.finish()]);
        self.rp.target_texture(0).map_or(Warped::Nothing, Warped::Texture)
    }

    fn on(&self) -> &'static str {
        "gpu"
    }

    fn set_mesh_slopes(&mut self, on: bool) {
        self.rp.slopes = on;
    }
}

impl<E: EyeReprojector + ?Sized> EyeReprojector for Box<E> {
    fn set_source(&mut self, src: &EyeFrame, fill: Option<&EyeFrame>) {
        (**self).set_source(src, fill)
    }
    fn warp(&mut self, cam: &Camera, method: Method, scale: u32) -> Warped<'_> {
        (**self).warp(cam, method, scale)
    }
    fn on(&self) -> &'static str {
        (**self).on()
    }
    fn set_mesh_slopes(&mut self, on: bool) {
        (**self).set_mesh_slopes(on)
    }
}
