//! VolPack `.den` density files (Marc Levoy's format, as in VolPack's examples/denfile.c):
//! a 62-byte header of 29 shorts and one int — version, then original, extracted and map
//! min/max/len triples, warps, and the voxel count — followed by u8 densities, x fastest.
//! The version short (1) tells the byte order.

use super::{file_stem, header_err, io_err, payload_bytes, read_payload, Dtype, LoadOptions};
use crate::volume::{Volume, VolumeError, VoxelData};
use std::io::Read;
use std::path::Path;

const HEADER: usize = 62;

pub fn load_den(path: &Path, opts: &LoadOptions) -> Result<Volume, VolumeError> {
    let f = std::fs::File::open(path).map_err(io_err(path))?;
    let mut h = Vec::with_capacity(HEADER);
    f.take(HEADER as u64).read_to_end(&mut h).map_err(io_err(path))?;
    if h.len() < HEADER {
        return Err(header_err(path, format!("only {} bytes, shorter than the 62-byte .den header", h.len())));
    }
    let swap = match [h[0], h[1]] {
        [1, 0] => false,
        [0, 1] => true,
        _ => return Err(header_err(path, "version short is not 1: not a .den file")),
    };
    let short = |k: usize| {
        let b = [h[2 * k], h[2 * k + 1]];
        if swap {
            i16::from_be_bytes(b)
        } else {
            i16::from_le_bytes(b)
        }
    };
    // map_len is shorts 25..28 (after version and eight triples).
    let dims = [short(25), short(26), short(27)];
    if dims.iter().any(|&d| d <= 0) {
        return Err(header_err(path, format!("map_len {dims:?} must be positive")));
    }
    let dims = dims.map(|d| d as u64);
    let b = [h[58], h[59], h[60], h[61]];
    let count = if swap { i32::from_be_bytes(b) } else { i32::from_le_bytes(b) };
    if count as i64 != (dims[0] * dims[1] * dims[2]) as i64 {
        return Err(header_err(path, format!("map_length {count} is not the product of map_len {dims:?}")));
    }
    let expected = payload_bytes(path, dims, Dtype::U8, opts)?;
    let bytes = read_payload(path, HEADER as u64, expected, dims)?;
    Volume::new(path, file_stem(path), dims.map(|d| d as usize), [1.0; 3], VoxelData::U8(bytes))
}

/// Writes a `.den`; only u8 volumes with dims that fit a short.
pub fn save_den(vol: &Volume, path: &Path) -> Result<(), VolumeError> {
    let VoxelData::U8(data) = &vol.data else {
        return Err(VolumeError::Unsupported { path: path.into(), msg: ".den holds u8 densities only".into() });
    };
    if vol.dims.iter().any(|&d| d > i16::MAX as usize) {
        return Err(VolumeError::Unsupported { path: path.into(), msg: ".den dims must fit in a short".into() });
    }
    let d = vol.dims.map(|d| d as i16);
    let mut shorts = vec![1i16];
    for _ in 0..3 {
        shorts.extend_from_slice(&[0, 0, 0]);
        shorts.extend_from_slice(&[d[0] - 1, d[1] - 1, d[2] - 1]);
        shorts.extend_from_slice(&d);
    }
    shorts.push(0);
    let mut bytes: Vec<u8> = shorts.iter().flat_map(|s| s.to_le_bytes()).collect();
    bytes.extend_from_slice(&(data.len() as i32).to_le_bytes());
    bytes.extend_from_slice(data);
    std::fs::write(path, bytes).map_err(io_err(path))
}
