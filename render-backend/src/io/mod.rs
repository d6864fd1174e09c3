//! Volume files: loaders and writers.
//!
//! Every loader checks sizes before it allocates: the dims' product must not overflow, must stay
//! under [`LoadOptions::max_bytes`], and must match the bytes the file holds. Gzip streams are
//! read through a bound of one byte more than expected, so a bomb cannot grow past the cap.

mod brick;
mod den;
mod dicom;
mod nifti;
mod nrrd;
mod raw;
pub mod series;

pub use brick::{read_brick, volume_dims};
pub use den::{load_den, save_den};
pub use dicom::{is_dicom_file, load_dicom, save_dicom_series, save_dicom_time_series};
pub use nifti::{load_nifti, save_nifti};
pub use nrrd::{load_nrrd, save_nrrd, NrrdEncoding};
pub use raw::{load_raw, save_raw};
pub use series::{save_nrrd_series, TimeSeries};

use crate::volume::{Volume, VolumeError, VoxelData};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Where Debian's libvolpack1-dev puts the MRI scan.
pub const BRAINSMALL_PATH: &str = "/usr/share/doc/libvolpack1-dev/examples/brainsmall.den";

#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// The largest voxel payload a loader will allocate.
    pub max_bytes: u64,
    /// Loading for a client: every file opened — the one named, a raw file's sidecar, a
    /// detached NRRD's data file — must resolve inside this folder, links followed.
    pub confine: Option<PathBuf>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { max_bytes: 4 << 30, confine: None }
    }
}

impl LoadOptions {
    /// `path`, checked against [`LoadOptions::confine`].
    pub(crate) fn check<'a>(&self, path: &'a Path) -> Result<&'a Path, VolumeError> {
        let Some(root) = &self.confine else { return Ok(path) };
        let root = root.canonicalize().map_err(io_err(root))?;
        let full = path.canonicalize().map_err(io_err(path))?;
        if !full.starts_with(&root) {
            return Err(VolumeError::Outside { path: path.to_path_buf(), root });
        }
        Ok(path)
    }
}

/// The brainsmall file: `$VOXWARP_BRAINSMALL`, else Debian's path.
pub fn brainsmall_path() -> PathBuf {
    std::env::var_os("VOXWARP_BRAINSMALL").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(BRAINSMALL_PATH))
}

/// Loads `builtin:NAME[:SIZE]`, `brainsmall`, or a file chosen by its extension.
pub fn load(spec: &str, opts: &LoadOptions) -> Result<Volume, VolumeError> {
    if let Some(rest) = spec.strip_prefix("builtin:") {
        return crate::builtin::from_spec(rest);
    }
    if spec == "brainsmall" {
        let p = brainsmall_path();
        if !p.exists() {
            return Err(VolumeError::BrainsmallMissing(p));
        }
        let mut v = load_den(&p, opts)?;
        v.name = "brainsmall".into();
        return Ok(v);
    }
    let path = Path::new(spec);
    // A numbered series as one volume: its first step.
    if spec.contains('%') {
        if let Some(s) = TimeSeries::open(path, opts)? {
            return s.load_step(0);
        }
    }
    load_file(path, opts)
}

pub fn load_file(path: &Path, opts: &LoadOptions) -> Result<Volume, VolumeError> {
    let path = opts.check(path)?;
    let name = path.file_name().map(|n| n.to_string_lossy().to_lowercase()).unwrap_or_default();
    if name.ends_with(".raw") {
        load_raw(path, opts)
    } else if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
        load_nrrd(path, opts)
    } else if name.ends_with(".nii") || name.ends_with(".nii.gz") {
        load_nifti(path, opts)
    } else if name.ends_with(".den") {
        load_den(path, opts)
    } else if path.is_dir() || name.ends_with(".dcm") || is_dicom_file(path) {
        load_dicom(path, opts)
    } else {
        Err(VolumeError::UnknownSource(path.display().to_string()))
    }
}

/// Stored voxel types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Dtype {
    U8,
    U16,
    F32,
}

impl Dtype {
    pub(crate) fn size(self) -> u64 {
        match self {
            Dtype::U8 => 1,
            Dtype::U16 => 2,
            Dtype::F32 => 4,
        }
    }

    pub(crate) fn of(data: &VoxelData) -> Self {
        match data {
            VoxelData::U8(_) => Dtype::U8,
            VoxelData::U16(_) => Dtype::U16,
            VoxelData::F32(_) => Dtype::F32,
        }
    }
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> VolumeError + '_ {
    move |source| VolumeError::Io { path: path.to_path_buf(), source }
}

pub(crate) fn header_err(path: &Path, msg: impl Into<String>) -> VolumeError {
    VolumeError::Header { path: path.to_path_buf(), msg: msg.into() }
}

/// Payload size for `dims`, checked against overflow and the cap.
pub(crate) fn payload_bytes(path: &Path, dims: [u64; 3], dtype: Dtype, opts: &LoadOptions) -> Result<u64, VolumeError> {
    let bytes = dims[0]
        .checked_mul(dims[1])
        .and_then(|v| v.checked_mul(dims[2]))
        .and_then(|v| v.checked_mul(dtype.size()))
        .filter(|&b| usize::try_from(b).is_ok())
        .ok_or(VolumeError::DimsOverflow { path: path.to_path_buf(), dims })?;
    if dims.contains(&0) {
        return Err(header_err(path, format!("dims {dims:?} contain a zero")));
    }
    if bytes > opts.max_bytes {
        return Err(VolumeError::TooLarge { path: path.to_path_buf(), dims, bytes, cap: opts.max_bytes });
    }
    Ok(bytes)
}

/// Reads exactly `expected` bytes at `offset` of an uncompressed file, after checking its length.
pub(crate) fn read_payload(path: &Path, offset: u64, expected: u64, dims: [u64; 3]) -> Result<Vec<u8>, VolumeError> {
    let mut f = File::open(path).map_err(io_err(path))?;
    let len = f.metadata().map_err(io_err(path))?.len();
    let found = len.saturating_sub(offset);
    if found < expected {
        return Err(VolumeError::Truncated { path: path.to_path_buf(), expected, found });
    }
    if found > expected {
        return Err(VolumeError::SizeMismatch { path: path.to_path_buf(), dims, expected, found });
    }
    f.seek(SeekFrom::Start(offset)).map_err(io_err(path))?;
    let mut buf = vec![0u8; expected as usize];
    f.read_exact(&mut buf).map_err(io_err(path))?;
    Ok(buf)
}

/// Reads exactly `expected` bytes from a decompressing reader, allocating no more than that.
pub(crate) fn read_gzip_payload(
    path: &Path,
    reader: impl Read,
    expected: u64,
    dims: [u64; 3],
) -> Result<Vec<u8>, VolumeError> {
    let mut buf = Vec::with_capacity(expected as usize);
    reader
        .take(expected + 1)
        .read_to_end(&mut buf)
        .map_err(|e| VolumeError::Gzip { path: path.to_path_buf(), msg: e.to_string() })?;
    let found = buf.len() as u64;
    if found < expected {
        return Err(VolumeError::Truncated { path: path.to_path_buf(), expected, found });
    }
    if found > expected {
        return Err(VolumeError::SizeMismatch { path: path.to_path_buf(), dims, expected, found: expected + 1 });
    }
    Ok(buf)
}

pub(crate) fn decode(bytes: &[u8], dtype: Dtype, little_endian: bool) -> VoxelData {
    match dtype {
        Dtype::U8 => VoxelData::U8(bytes.to_vec()),
        Dtype::U16 => {
            VoxelData::U16(
                bytes
                    .chunks_exact(2)
                    .map(|c| {
                        if little_endian {
                            u16::from_le_bytes([c[0], c[1]])
                        } else {
                            u16::from_be_bytes([c[0], c[1]])
                        }
                    })
                    .collect(),
            )
        }
        Dtype::F32 => VoxelData::F32(
            bytes
                .chunks_exact(4)
                .map(|c| {
                    let b = [c[0], c[1], c[2], c[3]];
                    if little_endian {
                        f32::from_le_bytes(b)
                    } else {
                        f32::from_be_bytes(b)
                    }
                })
                .collect(),
        ),
    }
}

/// Little-endian bytes of voxel data, for writers.
pub(crate) fn encode_le(data: &VoxelData) -> Vec<u8> {
    match data {
        VoxelData::U8(v) => v.clone(),
        VoxelData::U16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        VoxelData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}

pub(crate) fn file_stem(path: &Path) -> String {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    for ext in [".nii.gz", ".nrrd", ".nhdr", ".nii", ".raw", ".den"] {
        if let Some(s) = name.strip_suffix(ext) {
            return s.to_string();
        }
    }
    name
}

pub(crate) fn dims_u64(dims: [usize; 3]) -> [u64; 3] {
    dims.map(|d| d as u64)
}
