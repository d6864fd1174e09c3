//! The seam between whatever renders 2.5D frames and whatever ships or shows them: the render
//! server is generic over this trait, and render-backend implements it.

use crate::camera::Camera;
use crate::frame::{DepthHeuristic, Frame25D};
use crate::shading::{Gradient, Lighting, Shading};
use serde::{Deserialize, Serialize};
use std::str::FromStr;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Interp {
    Nearest,
    Trilinear,
}

impl FromStr for Interp {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nearest" => Ok(Interp::Nearest),
            "trilinear" => Ok(Interp::Trilinear),
            _ => Err(format!("unknown interpolation '{s}' (expected nearest or trilinear)")),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Compositing {
    /// Front-to-back "under" with early ray termination.
    FrontToBack,
    /// Maximum intensity projection.
    Mip,
}

/// How a source's frames are rendered, as far as their colour goes: what a viewer that renders
/// its own ground truth (`view --volume`) must match for its PSNR to mean anything (shaded frames
/// against an unshaded truth score ~15 dB whatever the warp does). Depth settings are left out:
/// frames are judged by colour, and the truth's depth heuristic is the viewer's.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Look {
    pub interp: Interp,
    pub compositing: Compositing,
    /// `None`: unshaded.
    pub shading: Option<Shading>,
    /// With shading: how the normal is estimated.
    pub gradient: Gradient,
    /// Ray-casting step, in units of the shortest voxel edge.
    pub step_voxels: f32,
    pub early_termination: f32,
    pub preintegrated: bool,
}

impl Look {
    /// Bounds a viewer holds a server's look to before rendering with it: a step below 1/64
    /// voxel (the finest any command renders is 1/16) would make its truth take hours.
    pub const MIN_STEP: f32 = 1.0 / 64.0;
    pub const MAX_STEP: f32 = 64.0;

    /// Refuses a look no server of ours sends, naming the field.
    pub fn check(&self) -> Result<(), String> {
        if !(Self::MIN_STEP..=Self::MAX_STEP).contains(&self.step_voxels) {
            return Err(format!("step {} voxels outside [1/64, 64]", self.step_voxels));
        }
        if !(self.early_termination > 0.0 && self.early_termination <= 1.0) {
            return Err(format!("early termination {} outside (0, 1]", self.early_termination));
        }
        if let Some(s) = &self.shading {
            let k = [s.ambient, s.diffuse, s.specular];
            if !k.iter().all(|k| (0.0..=16.0).contains(k)) || s.shininess > 1024 {
                return Err(format!("shading {s:?} outside [0, 16] (shininess at most 1024)"));
            }
        }
        Ok(())
    }
}

impl std::fmt::Display for Look {
    /// One line for logs and reports: `step 1, trilinear, shaded (central gradient)`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let interp = match self.interp {
            Interp::Nearest => "nearest",
            Interp::Trilinear => "trilinear",
        };
        write!(f, "step {}, {interp}", self.step_voxels)?;
        if self.compositing == Compositing::Mip {
            f.write_str(", MIP")?;
        }
        match self.shading {
            Some(_) => write!(f, ", shaded ({} gradient)", self.gradient.name())?,
            None => f.write_str(", unshaded")?,
        }
        if self.preintegrated {
            f.write_str(", pre-integrated")?;
        }
        Ok(())
    }
}

pub trait FrameSource: Send + Sync {
    /// Renders one eye's 2.5D frame for `camera` with the given depth heuristic, lit or (with
    /// [`Lighting::Display`]) unlit with normals. The error (a lost GPU device, a lighting
    /// the backend lacks) names the problem.
    fn render_frame(&self, camera: &Camera, heuristic: DepthHeuristic, lighting: Lighting) -> Result<Frame25D, String>;
    /// What is being rendered, for logs and reports.
    fn describe(&self) -> String;
    /// Time steps this source holds: 1 for a static volume.
    fn steps(&self) -> u32 {
        1
    }
    /// Renders time step `step` (below [`Self::steps`]); a static source has only step 0.
    fn render_step(
        &self,
        step: u32,
        camera: &Camera,
        heuristic: DepthHeuristic,
        lighting: Lighting,
    ) -> Result<Frame25D, String> {
        let _ = step;
        self.render_frame(camera, heuristic, lighting)
    }
    /// Why this source can render no frame any more (a lost MPI rank), or `None` while it can.
    /// A server ends the sessions of a failed source with this reason, rather than letting
    /// its clients ask again forever.
    fn failed(&self) -> Option<String> {
        None
    }
}

/// Where a render server's scenes come from: it opens what a client selects. Implementations
/// decide what may be named; nothing else is ever opened on a client's behalf.
pub trait Catalog: Send + Sync + 'static {
    /// Scene names clients may select.
    fn scenes(&self) -> Vec<String>;
    /// The scene and transfer function a new client starts with.
    fn default_scene(&self) -> (String, String);
    /// Opens a scene with a transfer function; the error names the problem for the client.
    fn open(&self, scene: &str, tf: &str) -> Result<std::sync::Arc<dyn FrameSource>, String>;
    /// How its frames are rendered, told to every client in its Welcome; `None` when unknown.
    fn look(&self) -> Option<Look> {
        None
    }
}
