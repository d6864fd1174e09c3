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
    /// Makes `src` this eye's source frame; uploads only when it is not the current one.
    fn set_source(&mut self, src: &EyeFrame);
    /// Warps the source to `cam` into this eye's own target. `scale` > 1: the display lowered
    /// its internal resolution by that much (`cam`'s viewport is already that small).
    fn warp(&mut self, cam: &Camera, method: Method, scale: u32) -> Warped<'_>;
    /// "cpu" or "gpu".
    fn on(&self) -> &'static str;
}

#[derive(Default)]
pub struct CpuEye {
    rp: Reprojector,
    src: Option<EyeFrame>,
    /// The source subsampled for a lowered resolution, made once per frame and scale.
    small: Option<(EyeSource, u32, reprojection::Frame25D)>,
}

impl EyeReprojector for CpuEye {
    fn set_source(&mut self, src: &EyeFrame) {
        self.src = Some(src.clone());
    }

    fn warp(&mut self, cam: &Camera, method: Method, scale: u32) -> Warped<'_> {
        let Some(s) = &self.src else { return Warped::Nothing };
        if scale <= 1 {
            return Warped::Image(self.rp.reproject(s.frame(), cam, method));
        }
        let key = s.source();
        if self.small.as_ref().is_none_or(|(k, sc, _)| (*k, *sc) != (key, scale)) {
            self.small = Some((key, scale, s.frame().downsample(scale)));
        }
        let small = &self.small.as_ref().expect("made above").2;
        Warped::Image(self.rp.reproject(small, cam, method))
    }

    fn on(&self) -> &'static str {
        "cpu"
    }
}

/// A GPU eye: its own reprojector (and target), on a device shared with the presenter.
pub struct GpuEye {
    rp: GpuReprojector,
    ctx: GpuContext,
    uploaded: Option<(EyeSource, usize)>,
}

impl GpuEye {
    pub fn new(ctx: &GpuContext, format: wgpu::TextureFormat) -> Self {
        Self { rp: GpuReprojector::with_format(ctx, format), ctx: ctx.clone(), uploaded: None }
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
    fn set_source(&mut self, src: &EyeFrame) {
        let key = (src.source(), src.index);
        if self.uploaded != Some(key) {
            self.rp.upload(src.frame());
            self.uploaded = Some(key);
        }
    }

    fn warp(&mut self, cam: &Camera, method: Method, _scale: u32) -> Warped<'_> {
        if self.uploaded.is_none() {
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
}

impl<E: EyeReprojector + ?Sized> EyeReprojector for Box<E> {
    fn set_source(&mut self, src: &EyeFrame) {
        (**self).set_source(src)
    }
    fn warp(&mut self, cam: &Camera, method: Method, scale: u32) -> Warped<'_> {
        (**self).warp(cam, method, scale)
    }
    fn on(&self) -> &'static str {
        (**self).on()
    }
}
