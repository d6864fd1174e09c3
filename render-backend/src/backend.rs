//! One handle over the backends, so callers pick one by name and render frames.

use crate::cpu::{CpuConfig, CpuError, CpuRenderer};
use crate::raycast::{Reference, RenderOutput, RenderSettings};
use crate::tf::{Lut, TransferFunction};
use crate::volume::Volume;
use reprojection::{Camera, DepthHeuristic, Frame25D, FrameSource};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BackendKind {
    /// The scalar reference ray caster (rows spread over the rayon pool).
    Reference,
    Cpu(CpuConfig),
}

pub struct Renderer {
    vol: Arc<Volume>,
    tf_name: String,
    inner: Inner,
}

enum Inner {
    Reference { lut: Lut, settings: RenderSettings },
    Cpu(CpuRenderer),
}

impl Renderer {
    pub fn new(
        vol: Arc<Volume>,
        tf: &TransferFunction,
        settings: RenderSettings,
        kind: BackendKind,
    ) -> Result<Self, CpuError> {
        let inner = match kind {
            BackendKind::Reference => Inner::Reference { lut: settings.lut(tf), settings },
            BackendKind::Cpu(cfg) => Inner::Cpu(CpuRenderer::new(vol.clone(), tf, settings, cfg)?),
        };
        Ok(Self { vol, tf_name: tf.name.clone(), inner })
    }

    pub fn render(&self, camera: &Camera) -> RenderOutput {
        self.render_with(camera, self.settings())
    }

    /// Renders with other settings of the same transfer function and step (another heuristic,
    /// depth precision or compositing).
    pub fn render_with(&self, camera: &Camera, settings: &RenderSettings) -> RenderOutput {
        match &self.inner {
            Inner::Reference { lut, .. } => Reference::new(&self.vol, lut, settings).render(camera),
            Inner::Cpu(c) => c.render_with(camera, settings),
        }
    }

    pub fn set_transfer_function(&mut self, tf: &TransferFunction) {
        self.tf_name = tf.name.clone();
        match &mut self.inner {
            Inner::Reference { lut, settings } => *lut = settings.lut(tf),
            Inner::Cpu(c) => c.set_transfer_function(tf),
        }
    }

    pub fn settings(&self) -> &RenderSettings {
        match &self.inner {
            Inner::Reference { settings, .. } => settings,
            Inner::Cpu(c) => c.settings(),
        }
    }

    pub fn volume(&self) -> &Arc<Volume> {
        &self.vol
    }

    pub fn backend_name(&self) -> &'static str {
        match self.inner {
            Inner::Reference { .. } => "reference",
            Inner::Cpu(_) => "cpu",
        }
    }

    pub fn simd_name(&self) -> &'static str {
        match &self.inner {
            Inner::Reference { .. } => "scalar",
            Inner::Cpu(c) => c.config().simd.name(),
        }
    }

    pub fn cpu(&self) -> Option<&CpuRenderer> {
        match &self.inner {
            Inner::Cpu(c) => Some(c),
            Inner::Reference { .. } => None,
        }
    }
}

impl FrameSource for Renderer {
    fn render_frame(&self, camera: &Camera, heuristic: DepthHeuristic) -> Frame25D {
        let settings = RenderSettings { heuristic, ..self.settings().clone() };
        self.render_with(camera, &settings).frame
    }

    fn describe(&self) -> String {
        format!("{} / {} ({} {})", self.vol.name, self.tf_name, self.backend_name(), self.simd_name())
    }
}
