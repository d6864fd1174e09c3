//! NIfTI-1 single-file volumes (`.nii`, `.nii.gz`), 3D scalar u8/u16/f32, either byte order.

use super::{
    dims_u64, encode_le, file_stem, header_err, io_err, payload_bytes, read_gzip_payload, read_payload, Dtype,
    LoadOptions,
};
use crate::volume::{Volume, VolumeError};
use flate2::read::GzDecoder;
use std::fs::File;
use std::io::{Read, Write};
use std::path::Path;

const HEADER: usize = 348;
const MAX_VOX_OFFSET: u64 = 1 << 20;

pub(crate) struct Header {
    pub(crate) dtype: Dtype,
    pub(crate) dims: [u64; 3],
    /// dim[4] of a 4D file (time); 1 for 3D.
    pub(crate) steps: u64,
    pub(crate) spacing: [f64; 3],
    pub(crate) little: bool,
    pub(crate) vox_offset: u64,
}

pub(crate) const HEADER_BYTES: usize = HEADER;

pub(crate) fn parse(path: &Path, h: &[u8; HEADER]) -> Result<Header, VolumeError> {
    let little =
        match (i32::from_le_bytes(h[0..4].try_into().unwrap()), i32::from_be_bytes(h[0..4].try_into().unwrap())) {
            (348, _) => true,
            (_, 348) => false,
            _ => return Err(header_err(path, "sizeof_hdr is not 348: not a NIfTI-1 file")),
        };
    if &h[344..348] != b"n+1\0" {
        return Err(VolumeError::Unsupported { path: path.into(), msg: "only single-file NIfTI-1 (magic n+1)".into() });
    }
    let i16_at = |o: usize| {
        let b = [h[o], h[o + 1]];
        if little {
            i16::from_le_bytes(b)
        } else {
            i16::from_be_bytes(b)
        }
    };
    let f32_at = |o: usize| {
        let b = [h[o], h[o + 1], h[o + 2], h[o + 3]];
        if little {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        }
    };
    let ndim = i16_at(40);
    // dim[4] is time; dims beyond it (vectors, tensors) must be 1.
    let extra: Vec<i16> = (5..=ndim.clamp(0, 7) as usize).map(|k| i16_at(40 + 2 * k)).collect();
    let steps = if ndim >= 4 { i16_at(48) } else { 1 };
    if !(3..=7).contains(&ndim) || extra.iter().any(|&d| d > 1) || steps < 1 {
        return Err(VolumeError::Unsupported {
            path: path.into(),
            msg: format!("dim[0] = {ndim}, dim[4] = {steps}: only 3D scalar volumes, and 3D over time (dim[4] steps)"),
        });
    }
    let dims = [i16_at(42), i16_at(44), i16_at(46)];
    if dims.iter().any(|&d| d <= 0) {
        return Err(header_err(path, format!("dims {dims:?} must be positive")));
    }
    let dtype = match i16_at(70) {
        2 => Dtype::U8,
        512 => Dtype::U16,
        16 => Dtype::F32,
        code => {
            let name = match code {
                4 => "int16",
                8 => "int32",
                64 => "float64",
                256 => "int8",
                _ => "unknown",
            };
            return Err(VolumeError::UnknownDtype {
                path: path.into(),
                dtype: format!("NIfTI datatype {code} ({name})"),
            });
        }
    };
    let spacing = [1, 2, 3].map(|k| {
        let s = f32_at(76 + 4 * k).abs() as f64;
        if s.is_finite() && s > 0.0 {
            s
        } else {
            1.0
        }
    });
    let off = f32_at(108);
    if !(off.is_finite() && off >= HEADER as f32 && (off as u64) <= MAX_VOX_OFFSET) {
        return Err(header_err(path, format!("vox_offset {off} is out of range")));
    }
    Ok(Header { dtype, dims: dims.map(|d| d as u64), steps: steps as u64, spacing, little, vox_offset: off as u64 })
}

pub fn load_nifti(path: &Path, opts: &LoadOptions) -> Result<Volume, VolumeError> {
    let gz = path.to_string_lossy().to_lowercase().ends_with(".gz");
    let file = File::open(path).map_err(io_err(path))?;
    let gzip_err = |e: std::io::Error| VolumeError::Gzip { path: path.into(), msg: e.to_string() };
    let mut head = [0u8; HEADER];
    let (h, bytes) = if gz {
        let mut r = GzDecoder::new(file);
        r.read_exact(&mut head).map_err(gzip_err)?;
        let h = parse(path, &head)?;
        if h.steps > 1 {
            return super::series::TimeSeries::open(path, opts)?.expect("a 4D NIfTI is a series").load_step(0);
        }
        let expected = payload_bytes(path, h.dims, h.dtype, opts)?;
        std::io::copy(&mut (&mut r).take(h.vox_offset - HEADER as u64), &mut std::io::sink()).map_err(gzip_err)?;
        let bytes = read_gzip_payload(path, r, expected, h.dims)?;
        (h, bytes)
    } else {
        let found = file.metadata().map_err(io_err(path))?.len();
        (&file)
            .take(HEADER as u64)
            .read_exact(&mut head)
            .map_err(|_| header_err(path, format!("only {found} bytes, shorter than a NIfTI-1 header")))?;
        let h = parse(path, &head)?;
        if h.steps > 1 {
            return super::series::TimeSeries::open(path, opts)?.expect("a 4D NIfTI is a series").load_step(0);
        }
        let expected = payload_bytes(path, h.dims, h.dtype, opts)?;
        let bytes = read_payload(path, h.vox_offset, expected, h.dims)?;
        (h, bytes)
    };
    let dims = h.dims.map(|d| d as usize);
    Volume::new(path, file_stem(path), dims, h.spacing, super::decode(&bytes, h.dtype, h.little))
}

/// Writes a little-endian single-file NIfTI-1; gzip-compressed when `path` ends in `.gz`.
pub fn save_nifti(vol: &Volume, path: &Path) -> Result<(), VolumeError> {
    let mut h = [0u8; HEADER];
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    let dims = dims_u64(vol.dims);
    if dims.iter().any(|&d| d > i16::MAX as u64) {
        return Err(VolumeError::Unsupported { path: path.into(), msg: "NIfTI-1 dims must fit in i16".into() });
    }
    let dim = [3i16, dims[0] as i16, dims[1] as i16, dims[2] as i16, 1, 1, 1, 1];
    for (k, d) in dim.iter().enumerate() {
        h[40 + 2 * k..42 + 2 * k].copy_from_slice(&d.to_le_bytes());
    }
    let (code, bitpix): (i16, i16) = match Dtype::of(&vol.data) {
        Dtype::U8 => (2, 8),
        Dtype::U16 => (512, 16),
        Dtype::F32 => (16, 32),
    };
    h[70..72].copy_from_slice(&code.to_le_bytes());
    h[72..74].copy_from_slice(&bitpix.to_le_bytes());
    let pixdim = [1.0f32, vol.spacing[0] as f32, vol.spacing[1] as f32, vol.spacing[2] as f32, 1.0, 1.0, 1.0, 1.0];
    for (k, p) in pixdim.iter().enumerate() {
        h[76 + 4 * k..80 + 4 * k].copy_from_slice(&p.to_le_bytes());
    }
    h[108..112].copy_from_slice(&352f32.to_le_bytes());
    h[112..116].copy_from_slice(&1f32.to_le_bytes());
    h[344..348].copy_from_slice(b"n+1\0");
    let mut bytes = h.to_vec();
    bytes.extend_from_slice(&[0; 4]); // no extensions
    bytes.extend_from_slice(&encode_le(&vol.data));
    if path.to_string_lossy().ends_with(".gz") {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        e.write_all(&bytes).map_err(io_err(path))?;
        bytes = e.finish().map_err(io_err(path))?;
    }
    std::fs::write(path, bytes).map_err(io_err(path))
}
