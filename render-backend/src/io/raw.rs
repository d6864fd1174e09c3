//! Raw voxels with a JSON sidecar (`name.json` beside `name.raw`):
//! `{"dims":[x,y,z],"dtype":"u8|u16|f32","spacing":[sx,sy,sz],"endian":"little"}`.

use super::{dims_u64, encode_le, file_stem, header_err, io_err, payload_bytes, read_payload, Dtype, LoadOptions};
use crate::volume::{Volume, VolumeError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Sidecar {
    dims: [u64; 3],
    dtype: String,
    #[serde(default = "unit_spacing")]
    spacing: [f64; 3],
    #[serde(default = "little")]
    endian: String,
}

fn unit_spacing() -> [f64; 3] {
    [1.0; 3]
}

fn little() -> String {
    "little".into()
}

pub(crate) fn sidecar_path(raw: &Path) -> PathBuf {
    raw.with_extension("json")
}

/// A sidecar's dims, type, spacing and byte order (little-endian: true).
pub(crate) fn read_sidecar(side: &Path, opts: &LoadOptions) -> Result<([u64; 3], Dtype, [f64; 3], bool), VolumeError> {
    opts.check(side)?;
    let text = std::fs::read_to_string(side).map_err(io_err(side))?;
    let meta: Sidecar = serde_json::from_str(&text).map_err(|e| header_err(side, e.to_string()))?;
    let dtype = match meta.dtype.as_str() {
        "u8" => Dtype::U8,
        "u16" => Dtype::U16,
        "f32" => Dtype::F32,
        other => return Err(VolumeError::UnknownDtype { path: side.into(), dtype: other.into() }),
    };
    let little = match meta.endian.as_str() {
        "little" => true,
        "big" => false,
        other => return Err(header_err(side, format!("endian '{other}' must be little or big"))),
    };
    Ok((meta.dims, dtype, meta.spacing, little))
}

pub fn load_raw(path: &Path, opts: &LoadOptions) -> Result<Volume, VolumeError> {
    let side = sidecar_path(path);
    let (dims, dtype, spacing, little) = read_sidecar(&side, opts)?;
    let bytes = payload_bytes(path, dims, dtype, opts)?;
    let buf = read_payload(path, 0, bytes, dims)?;
    Volume::new(path, file_stem(path), dims.map(|d| d as usize), spacing, super::decode(&buf, dtype, little))
}

/// Writes `path` (.raw, little-endian) and its JSON sidecar.
pub fn save_raw(vol: &Volume, path: &Path) -> Result<(), VolumeError> {
    let meta = Sidecar {
        dims: dims_u64(vol.dims),
        dtype: vol.data.dtype().into(),
        spacing: vol.spacing,
        endian: "little".into(),
    };
    let side = sidecar_path(path);
    std::fs::write(&side, serde_json::to_string(&meta).expect("sidecar serializes")).map_err(io_err(&side))?;
    std::fs::write(path, encode_le(&vol.data)).map_err(io_err(path))
}
