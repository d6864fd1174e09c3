//! One handle over the backends, so callers pick one by name and render frames.

use crate::cpu::{CpuConfig, CpuError, CpuRenderer};
use crate::raycast::{Reference, RenderOutput, RenderSettings};
use crate::tf::{Lut, TransferFunction};
use crate::volume::Volume;
use reprojection::Camera;

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BackendKind {
    /// The scalar reference ray caster (rows spread over the rayon pool).
    Reference,
    Cpu(CpuConfig),
}

pub struct Renderer<'a> {
    vol: &'a Volume,
    inner: Inner<'a>,
}

enum Inner<'a> {
    Reference { lut: Lut, settings: RenderSettings },
    Cpu(CpuRenderer<'a>),
}

impl<'a> Renderer<'a> {
    pub fn new(
        vol: &'a Volume,
        tf: &TransferFunction,
        settings: RenderSettings,
        kind: BackendKind,
    ) -> Result<Self, CpuError> {
        let inner = match kind {
            BackendKind::Reference => Inner::Reference { lut: settings.lut(tf), settings },
            BackendKind::Cpu(cfg) => Inner::Cpu(CpuRenderer::new(vol, tf, settings, cfg)?),
        };
        Ok(Self { vol, inner })
    }

    pub fn render(&self, camera: &Camera) -> RenderOutput {
        match &self.inner {
            Inner::Reference { lut, settings } => Reference::new(self.vol, lut, settings).render(camera),
            Inner::Cpu(c) => c.render(camera),
        }
    }

    pub fn set_transfer_function(&mut self, tf: &TransferFunction) {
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

    pub fn volume(&self) -> &'a Volume {
        self.vol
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

    pub fn cpu(&self) -> Option<&CpuRenderer<'a>> {
        match &self.inner {
            Inner::Cpu(c) => Some(c),
            Inner::Reference { .. } => None,
        }
    }
}
