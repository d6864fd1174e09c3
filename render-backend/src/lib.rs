//! The render side of voxwarp: volume → ray caster → 2.5D frame.
//!
//! - [`volume`]: the scalar field in its stored type, and how it is sampled;
//! - [`io`]: loaders (raw + JSON sidecar, NRRD, NIfTI-1, VolPack `.den`) and writers;
//! - [`builtin`]: analytic test volumes;
//! - [`tf`]: transfer functions and their lookup tables;
//! - [`raycast`]: render settings, ray setup and the scalar reference ray caster, the oracle for
//!   every faster backend;
//! - [`grid`]: the min/max macro cells of empty-space skipping, shared by the fast backends;
//! - [`cpu`]: the SIMD packet ray caster over a tile queue;
//! - [`gpu`]: the wgpu compute ray caster.

pub mod backend;
pub mod bricks;
pub mod builtin;
pub mod catalog;
pub mod cpu;
pub mod gpu;
pub mod grid;
pub mod io;
pub mod paths;
pub mod raycast;
pub mod series;
pub mod sortlast;
pub mod tf;
pub mod volume;

pub use backend::{BackendError, BackendKind, LayerCaster, ReferenceLayers, Renderer};
pub use raycast::{
    Compositing, DepthRangeMode, Interp, LayerCount, Lighting, RenderOutput, RenderSettings, RenderStats, Shading,
};
pub use tf::{Lut, TransferFunction};
pub use volume::{Volume, VolumeError, VoxelData};
