//! The display side of voxwarp, and the math both sides share.
//!
//! Data flows one way: a render backend produces a [`Frame25D`]; the display client
//! warps it to the current eye pose with [`warp::WarpChain`] and a [`reproject::Reprojector`];
//! [`metrics`] compares the result against a fresh rendering.
//!
//! Conventions, fixed once here and used by every crate:
//! - right-handed world, camera looks down −z, y up (glam `rh`);
//! - projections map to NDC z ∈ [0, 1] (wgpu / `glam::dcamera::rh::proj::directx`);
//! - window coordinates have their origin at the viewport's bottom-left; the centre of the pixel in
//!   image column `c`, row `r` (row 0 at the top, as stored) is `(l + c + 0.5, b + h − r − 0.5)`;
//! - window z equals NDC z, because the depth range of the viewport is [0, 1].

pub mod camera;
pub mod frame;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod metrics;
pub mod predict;
pub mod reproject;
pub mod shading;
pub mod source;
pub mod warp;

pub use camera::{Camera, Fov, Viewport};
pub use frame::{
    DepthBuffer, DepthChoice, DepthHeuristic, DepthPrecision, DepthRange, Eye, Frame25D, FrameChoices, Layer,
    LayerChoice, LayerError, SegmentMid, MAX_LAYERS,
};
pub use shading::{Gradient, Lighting, Normals, Shading};
pub use source::{Catalog, Compositing, FrameSource, Interp, Look};
