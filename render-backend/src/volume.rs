//! A scalar volume, kept in its stored type (u8, u16 or f32) and normalized to [0, 1] on sampling.
//!
//! Object space: the volume is a box centred at the origin whose longest side is 1, with
//! anisotropic spacing preserved. Voxel centres sit at texture coordinates (i + 0.5)/n, and
//! sampling clamps to the edge, as a GPU texture does.

use glam::DVec3;
use rayon::prelude::*;
use std::path::PathBuf;

/// Voxel data in its stored type.
#[derive(Clone, Debug, PartialEq)]
pub enum VoxelData {
    U8(Vec<u8>),
    U16(Vec<u16>),
    F32(Vec<f32>),
}

impl VoxelData {
    pub fn len(&self) -> usize {
        match self {
            VoxelData::U8(v) => v.len(),
            VoxelData::U16(v) => v.len(),
            VoxelData::F32(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn bytes_per_voxel(&self) -> usize {
        match self {
            VoxelData::U8(_) => 1,
            VoxelData::U16(_) => 2,
            VoxelData::F32(_) => 4,
        }
    }

    pub fn dtype(&self) -> &'static str {
        match self {
            VoxelData::U8(_) => "u8",
            VoxelData::U16(_) => "u16",
            VoxelData::F32(_) => "f32",
        }
    }

    #[inline]
    /// Whether `len` voxels from index `i` are bit for bit the same in both (same type only).
    pub fn same_run(&self, other: &VoxelData, i: usize, len: usize) -> bool {
        let r = i..i + len;
        match (self, other) {
            (VoxelData::U8(a), VoxelData::U8(b)) => a[r.clone()] == b[r],
            (VoxelData::U16(a), VoxelData::U16(b)) => a[r.clone()] == b[r],
            (VoxelData::F32(a), VoxelData::F32(b)) => {
                a[r.clone()].iter().zip(&b[r]).all(|(x, y)| x.to_bits() == y.to_bits())
            }
            _ => false,
        }
    }

    pub fn raw(&self, i: usize) -> f32 {
        match self {
            VoxelData::U8(v) => v[i] as f32,
            VoxelData::U16(v) => v[i] as f32,
            VoxelData::F32(v) => v[i],
        }
    }
}

/// Everything that can go wrong making a volume. Each names the source and the problem.
#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: truncated: dims need {expected} bytes of voxel data but only {found} are there")]
    Truncated { path: PathBuf, expected: u64, found: u64 },
    #[error("{path}: dims {dims:?} need {expected} bytes of voxel data but there are {found}")]
    SizeMismatch { path: PathBuf, dims: [u64; 3], expected: u64, found: u64 },
    #[error("{path}: dims {dims:?} overflow when multiplied out")]
    DimsOverflow { path: PathBuf, dims: [u64; 3] },
    #[error(
        "{path}: dims {dims:?} are {bytes} bytes, over the memory cap of {cap} bytes (raise it with --max-volume-mb)"
    )]
    TooLarge { path: PathBuf, dims: [u64; 3], bytes: u64, cap: u64 },
    #[error("{path}: unknown dtype '{dtype}' (expected u8, u16 or f32)")]
    UnknownDtype { path: PathBuf, dtype: String },
    #[error("{path}: corrupt gzip data: {msg}")]
    Gzip { path: PathBuf, msg: String },
    #[error("{path}: voxel {index} is {value}; float volumes must be finite (NaN and inf are rejected, not clamped)")]
    NonFinite { path: PathBuf, index: usize, value: f32 },
    #[error("{path}: bad header: {msg}")]
    Header { path: PathBuf, msg: String },
    #[error("{volume}: region {region:?} is not inside its {dims:?} voxels, or empty")]
    Region { volume: String, region: crate::bricks::Region, dims: [usize; 3] },
    #[error("{path}: resolves outside the data folder {root}; only files inside it may be opened")]
    Outside { path: PathBuf, root: PathBuf },
    #[error("{path}: unsupported: {msg}")]
    Unsupported { path: PathBuf, msg: String },
    #[error("{path}: not part of the series: {why}")]
    MixedSeries { path: PathBuf, why: String },
    #[error("{path}: the slices do not make a regular grid: {why}")]
    Geometry { path: PathBuf, why: String },
    #[error("unknown volume '{0}': expected a file (.raw + .json, .nrrd, .nhdr, .nii, .nii.gz, .den, .dcm), a DICOM folder, builtin:NAME or brainsmall")]
    UnknownSource(String),
    #[error(
        "unknown builtin '{0}' (expected marschner-lobb, nested-spheres, gradient, sphere or occluder, optionally with :SIZE)"
    )]
    UnknownBuiltin(String),
    #[error("brainsmall is not installed: expected {0} (install Debian's libvolpack1-dev, or set VOXWARP_BRAINSMALL)")]
    BrainsmallMissing(PathBuf),
}

#[derive(Clone, Debug)]
pub struct Volume {
    pub name: String,
    pub dims: [usize; 3],
    /// Voxel spacing in the file's units; only the ratios matter for rendering.
    pub spacing: [f64; 3],
    pub data: VoxelData,
    /// Raw values mapped to 0 and 1 on sampling.
    pub value_range: [f32; 2],
    /// A display window in raw values, low to high, where the file suggests one (DICOM Window
    /// Center/Width): `--tf window` draws it.
    pub window: Option<[f32; 2]>,
    pub(crate) scale: f32,
    pub(crate) offset: f32,
}

impl Volume {
    /// The voxels of `region` as a volume of their own (raw values kept; the value range is
    /// the region's, see [`Self::set_value_range`]).
    pub fn crop(&self, region: &crate::bricks::Region) -> Result<Self, VolumeError> {
        let dims: [usize; 3] = std::array::from_fn(|a| region[a].len());
        if region.iter().zip(self.dims).any(|(r, d)| r.start >= r.end || r.end > d) {
            return Err(VolumeError::Region { volume: self.name.clone(), region: region.clone(), dims: self.dims });
        }
        let idx = || {
            region[2].clone().flat_map(move |z| {
                region[1].clone().flat_map(move |y| region[0].clone().map(move |x| self.index(x, y, z)))
            })
        };
        let data = match &self.data {
            VoxelData::U8(d) => VoxelData::U8(idx().map(|i| d[i]).collect()),
            VoxelData::U16(d) => VoxelData::U16(idx().map(|i| d[i]).collect()),
            VoxelData::F32(d) => VoxelData::F32(idx().map(|i| d[i]).collect()),
        };
        Self::new(self.name.as_str(), format!("{} {region:?}", self.name), dims, self.spacing, data)
    }

    /// A volume's geometry without its voxels (box, voxel transform, step), for a rank that
    /// holds one brick ([`crate::raycast::Reference::brick`] samples the brick, never this).
    /// Sampling it panics.
    pub fn geometry_only(dims: [usize; 3], spacing: [f64; 3]) -> Result<Self, VolumeError> {
        let one = Self::new("geometry", "geometry", [1, 1, 1], spacing, VoxelData::U8(vec![0]))?;
        if dims.contains(&0) {
            return Err(VolumeError::Header { path: "geometry".into(), msg: format!("dims {dims:?}") });
        }
        Ok(Self { dims, data: VoxelData::U8(vec![]), ..one })
    }

    /// Makes a volume; `path` names the source in errors. Integer volumes map their full type
    /// range (u8) or their data range (u16) to [0, 1]; float volumes their data range, after
    /// rejecting NaN and inf.
    pub fn new(
        path: impl Into<PathBuf>,
        name: impl Into<String>,
        dims: [usize; 3],
        spacing: [f64; 3],
        data: VoxelData,
    ) -> Result<Self, VolumeError> {
        let path = path.into();
        let d64 = dims.map(|d| d as u64);
        let n = dims[0]
            .checked_mul(dims[1])
            .and_then(|v| v.checked_mul(dims[2]))
            .ok_or(VolumeError::DimsOverflow { path: path.clone(), dims: d64 })?;
        let bpv = data.bytes_per_voxel() as u64;
        if n != data.len() || n == 0 {
            return Err(VolumeError::SizeMismatch {
                path,
                dims: d64,
                expected: n as u64 * bpv,
                found: data.len() as u64 * bpv,
            });
        }
        if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(VolumeError::Header { path, msg: format!("spacing {spacing:?} must be positive and finite") });
        }
        let value_range = match &data {
            VoxelData::U8(_) => [0.0, 255.0],
            // In chunks over the pool: a 512³ scan is a tenth of a second on one core.
            VoxelData::U16(v) => {
                let (lo, hi) = v
                    .par_chunks(1 << 16)
                    .map(|c| c.iter().fold((u16::MAX, 0), |(lo, hi), &x| (lo.min(x), hi.max(x))))
                    .reduce(|| (u16::MAX, 0), |a, b| (a.0.min(b.0), a.1.max(b.1)));
                [lo as f32, hi as f32]
            }
            VoxelData::F32(v) => {
                let range = |c: &[f32]| {
                    c.iter().fold([f32::INFINITY, f32::NEG_INFINITY], |[lo, hi], &x| [lo.min(x), hi.max(x)])
                };
                let [lo, hi] = v
                    .par_chunks(1 << 16)
                    .map(range)
                    .reduce(|| [f32::INFINITY, f32::NEG_INFINITY], |a, b| [a[0].min(b[0]), a[1].max(b[1])]);
                // NaN escapes min/max, inf does not: look for the first bad voxel only when
                // the range says there is one.
                if !(lo.is_finite() && hi.is_finite()) || v.par_chunks(1 << 16).any(|c| c.iter().any(|x| x.is_nan())) {
                    if let Some((index, &value)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                        return Err(VolumeError::NonFinite { path, index, value });
                    }
                }
                [lo, hi]
            }
        };
        let span = value_range[1] - value_range[0];
        let scale = if span > 0.0 { 1.0 / span } else { 0.0 };
        Ok(Self {
            name: name.into(),
            dims,
            spacing,
            data,
            value_range,
            window: None,
            scale,
            offset: -value_range[0] * scale,
        })
    }

    /// Maps raw values `range` to [0, 1] instead of this volume's own range: the steps of a
    /// time series share one mapping, so a value looks the same at every step.
    pub fn set_value_range(&mut self, range: [f32; 2]) {
        let span = range[1] - range[0];
        self.scale = if span > 0.0 { 1.0 / span } else { 0.0 };
        self.offset = -range[0] * self.scale;
        self.value_range = range;
    }

    pub fn voxel_count(&self) -> usize {
        self.data.len()
    }

    pub fn voxel_bytes(&self) -> usize {
        self.data.len() * self.data.bytes_per_voxel()
    }

    /// Side lengths in object space; the longest is 1.
    pub fn extent(&self) -> DVec3 {
        let e = DVec3::new(
            self.dims[0] as f64 * self.spacing[0],
            self.dims[1] as f64 * self.spacing[1],
            self.dims[2] as f64 * self.spacing[2],
        );
        e / e.max_element()
    }

    pub fn box_min(&self) -> DVec3 {
        -self.extent() * 0.5
    }

    pub fn box_max(&self) -> DVec3 {
        self.extent() * 0.5
    }

    /// Radius of the bounding sphere, for "view all" cameras.
    pub fn bounding_radius(&self) -> f64 {
        self.extent().length() * 0.5
    }

    /// The edge length of one voxel along its shortest axis, in object units: the step the
    /// transfer function's opacities are defined for (Δs₀).
    pub fn unit_step(&self) -> f64 {
        let e = self.extent();
        (0..3).map(|a| e[a] / self.dims[a] as f64).fold(f64::INFINITY, f64::min)
    }

    /// Scale and offset that normalize raw values: `raw · scale + offset` ∈ [0, 1].
    pub fn normalization(&self) -> (f32, f32) {
        (self.scale, self.offset)
    }

    #[inline]
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        (z * self.dims[1] + y) * self.dims[0] + x
    }

    /// The normalized value of one voxel.
    #[inline]
    pub fn voxel(&self, x: usize, y: usize, z: usize) -> f32 {
        self.data.raw(self.index(x, y, z)) * self.scale + self.offset
    }

    /// Per-axis `(scale, offset)` with voxel = p · scale + offset: object space → continuous voxel
    /// coordinates (voxel centres at integers). Every backend uses this same f32 map.
    pub fn voxel_transform(&self) -> ([f32; 3], [f32; 3]) {
        let e = self.extent();
        let scale = std::array::from_fn(|a| (self.dims[a] as f64 / e[a]) as f32);
        let offset = std::array::from_fn(|a| (self.dims[a] as f64 * 0.5 - 0.5) as f32);
        (scale, offset)
    }

    /// Object-space point → continuous voxel coordinates, by [`Self::voxel_transform`].
    #[inline]
    pub fn to_voxel(&self, p: [f32; 3], (scale, offset): &([f32; 3], [f32; 3])) -> [f32; 3] {
        std::array::from_fn(|a| p[a] * scale[a] + offset[a])
    }

    /// Nearest-neighbour sample at continuous voxel coordinates, clamped to the edge.
    #[inline]
    pub fn sample_nearest(&self, v: [f32; 3]) -> f32 {
        let i = |a: usize| ((v[a] + 0.5).floor().max(0.0) as usize).min(self.dims[a] - 1);
        self.voxel(i(0), i(1), i(2))
    }

    /// Trilinear sample at continuous voxel coordinates, clamped to the edge.
    #[inline]
    pub fn sample_trilinear(&self, v: [f32; 3]) -> f32 {
        let mut i0 = [0usize; 3];
        let mut i1 = [0usize; 3];
        let mut f = [0f32; 3];
        for a in 0..3 {
            let c = v[a].clamp(0.0, (self.dims[a] - 1) as f32);
            let fl = c.floor();
            i0[a] = fl as usize;
            i1[a] = (i0[a] + 1).min(self.dims[a] - 1);
            f[a] = c - fl;
        }
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        let c00 = lerp(self.voxel(i0[0], i0[1], i0[2]), self.voxel(i1[0], i0[1], i0[2]), f[0]);
        let c10 = lerp(self.voxel(i0[0], i1[1], i0[2]), self.voxel(i1[0], i1[1], i0[2]), f[0]);
        let c01 = lerp(self.voxel(i0[0], i0[1], i1[2]), self.voxel(i1[0], i0[1], i1[2]), f[0]);
        let c11 = lerp(self.voxel(i0[0], i1[1], i1[2]), self.voxel(i1[0], i1[1], i1[2]), f[0]);
        lerp(lerp(c00, c10, f[1]), lerp(c01, c11, f[1]), f[2])
    }
}
