//! The seam between whatever renders 2.5D frames and whatever ships or shows them: the render
//! server is generic over this trait, and render-backend implements it.

use crate::camera::Camera;
use crate::frame::{DepthHeuristic, Frame25D};
use crate::shading::Lighting;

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
}
