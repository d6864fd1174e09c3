//! One handle over the backends, so callers pick one by name and render frames.

use crate::cpu::{CpuConfig, CpuError, CpuRenderer};
use crate::gpu::{GpuConfig, GpuRenderError, GpuRenderer};
use crate::raycast::layers::{Cut, DepthAxis, ProbeBins, Slabs, MIN_APART_VOXELS};
use crate::raycast::{Reference, RenderOutput, RenderSettings};
use crate::tf::{Lut, TransferFunction};
use crate::volume::Volume;
use reprojection::gpu::GpuContext;
use reprojection::{Camera, DepthHeuristic, Frame25D, FrameSource, Lighting};

use std::sync::Arc;

#[derive(Clone, Debug)]
pub enum BackendKind {
    /// The scalar reference ray caster (rows spread over the rayon pool).
    Reference,
    Cpu(CpuConfig),
    /// The wgpu compute ray caster on this context's device.
    Gpu(Box<GpuContext>, GpuConfig),
}

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error(transparent)]
    Cpu(#[from] CpuError),
    #[error(transparent)]
    Gpu(#[from] GpuRenderError),
}

pub struct Renderer {
    vol: Arc<Volume>,
    tf: TransferFunction,
    inner: Inner,
}

enum Inner {
    Reference { lut: Lut, settings: RenderSettings },
    Cpu(CpuRenderer),
    Gpu(Box<GpuRenderer>),
}

impl Renderer {
    pub fn new(
        vol: Arc<Volume>,
        tf: &TransferFunction,
        settings: RenderSettings,
        kind: BackendKind,
    ) -> Result<Self, BackendError> {
        Self::after(vol, tf, settings, kind, None)
    }

    /// A renderer of a later time step than `prev`'s: its empty-space grid is `prev`'s, rebuilt
    /// where the voxels changed.
    pub fn after(
        vol: Arc<Volume>,
        tf: &TransferFunction,
        settings: RenderSettings,
        kind: BackendKind,
        prev: Option<&Renderer>,
    ) -> Result<Self, BackendError> {
        let seed = prev.and_then(|p| Some((p.grid()?, &*p.vol)));
        let inner = match kind {
            BackendKind::Reference => Inner::Reference { lut: settings.lut(tf), settings },
            BackendKind::Cpu(cfg) => Inner::Cpu(CpuRenderer::new_seeded(vol.clone(), tf, settings, cfg, seed)?),
            BackendKind::Gpu(ctx, cfg) => {
                Inner::Gpu(Box::new(GpuRenderer::new_seeded(&ctx, vol.clone(), tf, settings, cfg, seed)?))
            }
        };
        Ok(Self { vol, tf: tf.clone(), inner })
    }

    /// The empty-space grid (none for the reference, or with skipping off).
    pub fn grid(&self) -> Option<&crate::grid::MacroGrid> {
        match &self.inner {
            Inner::Reference { .. } => None,
            Inner::Cpu(c) => c.grid(),
            Inner::Gpu(g) => g.grid(),
        }
    }

    /// Cells the grid computed when this renderer was made.
    pub fn grid_cells_built(&self) -> usize {
        match &self.inner {
            Inner::Reference { .. } => 0,
            Inner::Cpu(c) => c.grid_cells_built,
            Inner::Gpu(g) => g.grid_cells_built,
        }
    }

    pub fn render(&self, camera: &Camera) -> Result<RenderOutput, BackendError> {
        self.render_with(camera, self.settings())
    }

    /// Renders with other settings of the same transfer function and step (another heuristic,
    /// depth precision or compositing). Only the GPU backend can fail (a lost device).
    pub fn render_with(&self, camera: &Camera, settings: &RenderSettings) -> Result<RenderOutput, BackendError> {
        // Fitted after rendering, the same way for every backend (and sort-last's frames):
        // render at 16 bits over the box, then re-quantize over the content.
        let raw = RenderSettings { depth_precision: settings.raw_precision(), ..settings.clone() };
        let mut out = self.render_raw(camera, &raw)?;
        out.settle(settings, settings.step(&self.vol) as f64);
        Ok(out)
    }

    fn render_raw(&self, camera: &Camera, settings: &RenderSettings) -> Result<RenderOutput, BackendError> {
        if settings.layers.max() > 1 {
            let caster: &dyn LayerCaster = match &self.inner {
                Inner::Cpu(c) => c,
                Inner::Reference { lut, .. } => &ReferenceLayers { vol: &self.vol, lut },
                Inner::Gpu(g) => g.as_ref(),
            };
            return render_layered(&self.vol, settings, camera, caster);
        }
        Ok(match &self.inner {
            Inner::Reference { lut, .. } => Reference::new(&self.vol, lut, settings).render(camera),
            Inner::Cpu(c) => c.render_with(camera, settings),
            Inner::Gpu(g) => g.render_with(camera, settings)?,
        })
    }

    pub fn set_transfer_function(&mut self, tf: &TransferFunction) {
        self.tf = tf.clone();
        match &mut self.inner {
            Inner::Reference { lut, settings } => *lut = settings.lut(tf),
            Inner::Cpu(c) => c.set_transfer_function(tf),
            Inner::Gpu(g) => g.set_transfer_function(tf),
        }
    }

    pub fn settings(&self) -> &RenderSettings {
        match &self.inner {
            Inner::Reference { settings, .. } => settings,
            Inner::Cpu(c) => c.settings(),
            Inner::Gpu(g) => g.settings(),
        }
    }

    pub fn volume(&self) -> &Arc<Volume> {
        &self.vol
    }

    pub fn backend_name(&self) -> &'static str {
        match self.inner {
            Inner::Reference { .. } => "reference",
            Inner::Cpu(_) => "cpu",
            Inner::Gpu(_) => "gpu",
        }
    }

    /// The SIMD path, or for the GPU the adapter.
    pub fn simd_name(&self) -> String {
        match &self.inner {
            Inner::Reference { .. } => "scalar".into(),
            Inner::Cpu(c) => c.config().simd.name().into(),
            Inner::Gpu(g) => g.context().describe(),
        }
    }

    pub fn cpu(&self) -> Option<&CpuRenderer> {
        match &self.inner {
            Inner::Cpu(c) => Some(c),
            _ => None,
        }
    }

    pub fn gpu(&self) -> Option<&GpuRenderer> {
        match &self.inner {
            Inner::Gpu(g) => Some(g),
            _ => None,
        }
    }
}

/// Pixels of the probe that places a frame's slabs, per pixel of the frame (one in 16).
const PROBE_SCALE: f64 = 0.25;
/// Bins of the probe's opacity histogram over the box's eye depths.
const PROBE_BINS: usize = 256;

/// A ray caster that cuts multi-layer frames (`raycast::layers`): the probe that places the
/// slabs, and the frame cut at them. The SIMD packets ([`CpuRenderer`]), the GPU kernel
/// ([`GpuRenderer`]) and the scalar tracer ([`ReferenceLayers`]) each cut by the same rule, and
/// [`render_layered`] drives any of them.
pub trait LayerCaster {
    /// Every contribution's opacity, binned by eye depth (`raycast::layers::Segmenter::add_to`),
    /// at `camera`'s resolution (shading is the caller's to turn off).
    fn probe(&self, camera: &Camera, settings: &RenderSettings, bins: ProbeBins) -> Result<Vec<f64>, BackendError>;

    /// A frame cut at `slabs`: `settings.layers.max()` layers, segment k in layer k.
    fn render_slabs(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        axis: DepthAxis,
        slabs: &Slabs,
    ) -> Result<RenderOutput, BackendError>;
}

/// The scalar tracer as a [`LayerCaster`]: one ray at a time, the others' reference.
pub struct ReferenceLayers<'a> {
    pub vol: &'a Volume,
    pub lut: &'a Lut,
}

impl LayerCaster for ReferenceLayers<'_> {
    fn probe(&self, camera: &Camera, settings: &RenderSettings, p: ProbeBins) -> Result<Vec<f64>, BackendError> {
        // The tracer segments only when asked for layers, so the probe keeps `settings`'s.
        let hist = std::sync::Mutex::new(vec![0f64; p.bins.max(1)]);
        Reference::new(self.vol, self.lut, settings).with_cut(Cut::Histogram(p.axis, p.lo, p.hi, &hist)).render(camera);
        Ok(hist.into_inner().unwrap_or_else(|e| e.into_inner()))
    }

    fn render_slabs(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        axis: DepthAxis,
        slabs: &Slabs,
    ) -> Result<RenderOutput, BackendError> {
        Ok(Reference::new(self.vol, self.lut, settings).with_cut(Cut::Slabs(axis, slabs)).render(camera))
    }
}

/// A layered frame: a probe at a quarter of the resolution histograms where along the view axis
/// the frame's opacity lies, [`Slabs::from_histogram`] cuts that at the same depths for every
/// ray, and the frame is rendered with those slabs. Per-ray cuts tore where neighbouring rays
/// cut differently (a shell starting, a chord growing past the split distance); slabs move a
/// layer's content smoothly across the image (`raycast::layers`).
fn render_layered(
    vol: &Volume,
    settings: &RenderSettings,
    camera: &Camera,
    caster: &dyn LayerCaster,
) -> Result<RenderOutput, BackendError> {
    let axis = DepthAxis::of(camera);
    let (lo, hi) = (0..8).fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), i| {
        let (a, b) = (vol.box_min(), vol.box_max());
        let c = [
            if i & 1 == 0 { a.x } else { b.x },
            if i & 2 == 0 { a.y } else { b.y },
            if i & 4 == 0 { a.z } else { b.z },
        ];
        let z = axis.depth(c.map(|v| v as f32));
        (lo.min(z), hi.max(z))
    });
    let hi = hi.max(lo + 1e-6);
    let probe = Camera { viewport: camera.viewport.scaled(PROBE_SCALE), ..*camera };
    let quiet = RenderSettings { shading: None, ..settings.clone() };
    let hist = caster.probe(&probe, &quiet, ProbeBins { axis, lo, hi, bins: PROBE_BINS })?;
    let min_apart = MIN_APART_VOXELS * vol.unit_step() as f32;
    let slabs = Slabs::from_histogram(&hist, lo, hi, settings.layers.max(), min_apart);
    caster.render_slabs(camera, settings, axis, &slabs)
}

impl FrameSource for Renderer {
    fn render_frame(&self, camera: &Camera, heuristic: DepthHeuristic, lighting: Lighting) -> Result<Frame25D, String> {
        let settings = RenderSettings { heuristic, lighting, ..self.settings().clone() };
        self.render_with(camera, &settings).map(|o| o.frame).map_err(|e| e.to_string())
    }

    fn describe(&self) -> String {
        format!("{} / {} ({} {})", self.vol.name, self.tf.name, self.backend_name(), self.simd_name())
    }
}
