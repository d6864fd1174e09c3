//! One brick of a volume file, read alone: a rank of a sort-last renderer reads only the voxels
//! it holds, a strided sub-block (one read per row, or per slab where rows are whole), never the
//! whole file. Raw (with its sidecar), NRRD with raw encoding (attached or detached) and
//! uncompressed NIfTI-1 can be read so; a compressed file can only be read from its start.

use super::{decode, file_stem, header_err, io_err, payload_bytes, Dtype, LoadOptions};
use crate::bricks::Region;
use crate::volume::{Volume, VolumeError};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Where a file's voxels are: the data file, the first voxel's byte offset, and their layout.
struct Layout {
    data: PathBuf,
    offset: u64,
    dims: [u64; 3],
    dtype: Dtype,
    little: bool,
    spacing: [f64; 3],
}

fn layout(path: &Path, opts: &LoadOptions) -> Result<Layout, VolumeError> {
    let path = opts.check(path)?;
    let name = path.file_name().map(|n| n.to_string_lossy().to_lowercase()).unwrap_or_default();
    let unsupported = |msg: &str| VolumeError::Unsupported { path: path.into(), msg: msg.into() };
    if name.ends_with(".raw") {
        let (dims, dtype, spacing, little) = super::raw::read_sidecar(&super::raw::sidecar_path(path), opts)?;
        Ok(Layout { data: path.into(), offset: 0, dims, dtype, little, spacing })
    } else if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
        let h = super::nrrd::parse_header(path)?;
        if h.encoding != super::NrrdEncoding::Raw {
            return Err(unsupported("a brick is read from raw NRRD data; gzip is read from its start only"));
        }
        if h.steps > 1 {
            return Err(unsupported("a brick of a 4D NRRD"));
        }
        let (data, offset) = super::nrrd::data_location(path, &h, opts)?;
        Ok(Layout { data, offset, dims: h.dims, dtype: h.dtype, little: h.little, spacing: h.spacing })
    } else if name.ends_with(".nii") {
        let mut head = [0u8; super::nifti::HEADER_BYTES];
        File::open(path)
            .and_then(|mut f| f.read_exact(&mut head))
            .map_err(|_| header_err(path, "shorter than a NIfTI-1 header"))?;
        let h = super::nifti::parse(path, &head)?;
        if h.steps > 1 {
            return Err(unsupported("a brick of a 4D NIfTI"));
        }
        Ok(Layout {
            data: path.into(),
            offset: h.vox_offset,
            dims: h.dims,
            dtype: h.dtype,
            little: h.little,
            spacing: h.spacing,
        })
    } else {
        Err(unsupported("bricks are read from .raw, raw .nrrd/.nhdr and uncompressed .nii files"))
    }
}

/// The dimensions of the volume in `path`, from its header alone.
pub fn volume_dims(path: &Path, opts: &LoadOptions) -> Result<[usize; 3], VolumeError> {
    Ok(layout(path, opts)?.dims.map(|d| d as usize))
}

/// Reads the voxels of `region` of the volume in `path` (a brick's held box). The volume is
/// named after the file and the region; its value range is the brick's (a renderer sets the
/// whole volume's, so every brick maps values alike).
pub fn read_brick(path: &Path, region: &Region, opts: &LoadOptions) -> Result<Volume, VolumeError> {
    let l = layout(path, opts)?;
    let [nx, ny, nz] = l.dims.map(|d| d as usize);
    if region.iter().zip([nx, ny, nz]).any(|(r, n)| r.start >= r.end || r.end > n) {
        return Err(header_err(path, format!("brick {region:?} is not inside the volume's {nx}×{ny}×{nz} voxels")));
    }
    let bdims: [usize; 3] = std::array::from_fn(|a| region[a].len());
    let bytes = payload_bytes(path, bdims.map(|d| d as u64), l.dtype, opts)? as usize;
    let bpv = l.dtype.size() as usize;
    // Only this brick's bytes must be there: the file up to its last voxel.
    let last = ((region[2].end - 1) * ny + region[1].end - 1) * nx + region[0].end;
    let need = l.offset + (last * bpv) as u64;
    let len = l.data.metadata().map_err(io_err(&l.data))?.len();
    if len < need {
        return Err(VolumeError::Truncated { path: l.data.clone(), expected: need, found: len });
    }
    let mut f = File::open(&l.data).map_err(io_err(&l.data))?;
    let mut buf = vec![0u8; bytes];
    let row = bdims[0] * bpv;
    // Whole rows of consecutive y lie end to end: one read per z slab then.
    let run = if bdims[0] == nx { row * bdims[1] } else { row };
    let mut at = 0;
    for z in region[2].clone() {
        let ys = if bdims[0] == nx { region[1].start..region[1].start + 1 } else { region[1].clone() };
        for y in ys {
            let voxel = (z * ny + y) * nx + region[0].start;
            f.seek(SeekFrom::Start(l.offset + (voxel * bpv) as u64)).map_err(io_err(&l.data))?;
            f.read_exact(&mut buf[at..at + run]).map_err(io_err(&l.data))?;
            at += run;
        }
    }
    debug_assert_eq!(at, bytes);
    let name = format!(
        "{}[{}..{}, {}..{}, {}..{}]",
        file_stem(path),
        region[0].start,
        region[0].end,
        region[1].start,
        region[1].end,
        region[2].start,
        region[2].end
    );
    Volume::new(path, name, bdims, l.spacing, decode(&buf, l.dtype, l.little))
}
