//! NRRD (<http://teem.sourceforge.net/nrrd/format.html>): attached `.nrrd` or detached `.nhdr`,
//! raw or gzip encoding, 3D scalar u8/u16/f32.

use super::{
    dims_u64, encode_le, file_stem, header_err, io_err, payload_bytes, read_gzip_payload, read_payload, Dtype,
    LoadOptions,
};
use crate::volume::{Volume, VolumeError};
use flate2::read::GzDecoder;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

const MAX_HEADER: u64 = 64 * 1024;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NrrdEncoding {
    Raw,
    Gzip,
}

pub(crate) struct Header {
    pub(crate) dtype: Dtype,
    pub(crate) dims: [u64; 3],
    /// The fourth axis (time) of a 4D file; 1 for 3D.
    pub(crate) steps: u64,
    pub(crate) spacing: [f64; 3],
    pub(crate) encoding: NrrdEncoding,
    pub(crate) little: bool,
    data_file: Option<String>,
    /// Byte offset of attached data.
    data_offset: u64,
}

pub(crate) fn parse_header(path: &Path) -> Result<Header, VolumeError> {
    let f = File::open(path).map_err(io_err(path))?;
    let mut head = Vec::new();
    f.take(MAX_HEADER).read_to_end(&mut head).map_err(io_err(path))?;
    let end = head.windows(2).position(|w| w == b"\n\n");
    let text_end = end.map(|e| e + 1).unwrap_or(head.len());
    if end.is_none() && head.len() as u64 >= MAX_HEADER {
        return Err(header_err(path, format!("no end of header within {MAX_HEADER} bytes")));
    }
    let text = std::str::from_utf8(&head[..text_end]).map_err(|_| header_err(path, "header is not text"))?;
    let mut lines = text.lines();
    match lines.next() {
        Some(m) if m.starts_with("NRRD000") => {}
        _ => return Err(header_err(path, "missing the NRRD000X magic line")),
    }
    let (mut dtype, mut dims, mut spacing, mut encoding, mut little, mut data_file) =
        (None, None, [1.0; 3], NrrdEncoding::Raw, true, None);
    let (mut steps, mut four) = (1, false);
    let mut dimension = None;
    for line in lines {
        if line.starts_with('#') || line.is_empty() || line.contains(":=") {
            continue;
        }
        let Some((key, value)) = line.split_once(':') else {
            return Err(header_err(path, format!("line '{line}' is not 'field: value'")));
        };
        let value = value.trim();
        match key.trim() {
            "type" => {
                dtype = Some(match value {
                    "uchar" | "unsigned char" | "uint8" | "uint8_t" => Dtype::U8,
                    "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => Dtype::U16,
                    "float" => Dtype::F32,
                    other => return Err(VolumeError::UnknownDtype { path: path.into(), dtype: other.into() }),
                })
            }
            "dimension" => dimension = value.parse::<u32>().ok(),
            "sizes" => {
                let v: Result<Vec<u64>, _> = value.split_whitespace().map(str::parse).collect();
                match v.as_deref() {
                    Ok([x, y, z]) => dims = Some([*x, *y, *z]),
                    Ok([x, y, z, t]) => (dims, steps, four) = (Some([*x, *y, *z]), *t, true),
                    _ => {
                        return Err(header_err(
                            path,
                            format!("sizes '{value}' must be three (or, over time, four) whole numbers"),
                        ))
                    }
                }
            }
            "spacings" => {
                let v: Vec<f64> = value.split_whitespace().filter_map(|s| s.parse().ok()).collect();
                if let [x, y, z, ..] = v[..] {
                    spacing = [x, y, z];
                }
            }
            "space directions" => {
                let mut norms = Vec::new();
                for vec in value.split_whitespace() {
                    let comps: Vec<f64> =
                        vec.trim_matches(|c| c == '(' || c == ')').split(',').filter_map(|s| s.parse().ok()).collect();
                    // A time axis has no direction ("none").
                    if !comps.is_empty() {
                        norms.push(comps.iter().map(|c| c * c).sum::<f64>().sqrt());
                    }
                }
                if let [x, y, z] = norms[..] {
                    spacing = [x, y, z];
                }
            }
            "encoding" => {
                encoding = match value {
                    "raw" => NrrdEncoding::Raw,
                    "gzip" | "gz" => NrrdEncoding::Gzip,
                    other => {
                        return Err(VolumeError::Unsupported { path: path.into(), msg: format!("encoding '{other}'") })
                    }
                }
            }
            "endian" => little = value != "big",
            "data file" | "datafile" => data_file = Some(value.to_string()),
            "byte skip" | "line skip" if value != "0" => {
                return Err(VolumeError::Unsupported { path: path.into(), msg: format!("{} {value}", key.trim()) })
            }
            _ => {}
        }
    }
    if dimension != Some(3) && !(dimension == Some(4) && dims.is_some()) {
        return Err(VolumeError::Unsupported {
            path: path.into(),
            msg: "only 3D scalar volumes (dimension: 3) and 3D over time (dimension: 4, time last)".into(),
        });
    }
    if steps == 0 || (dimension == Some(3) && four) || (dimension == Some(4) && !four) {
        return Err(header_err(
            path,
            format!("dimension {dimension:?} does not match the sizes, or a time axis of 0 steps"),
        ));
    }
    Ok(Header {
        steps,
        dtype: dtype.ok_or_else(|| header_err(path, "no 'type' field"))?,
        dims: dims.ok_or_else(|| header_err(path, "no 'sizes' field"))?,
        spacing,
        encoding,
        little,
        data_file,
        data_offset: end.map(|e| e as u64 + 2).unwrap_or(head.len() as u64),
    })
}

/// Where a header's voxels are: its own file after the header, or the data file it names.
pub(crate) fn data_location(
    path: &Path,
    h: &Header,
    opts: &LoadOptions,
) -> Result<(std::path::PathBuf, u64), VolumeError> {
    let (data_path, offset) = match &h.data_file {
        Some(f) if f.starts_with("LIST") || f.contains('%') => {
            return Err(VolumeError::Unsupported { path: path.into(), msg: "multi-file data".into() })
        }
        Some(f) => (path.parent().unwrap_or(Path::new(".")).join(f), 0),
        None => (path.to_path_buf(), h.data_offset),
    };
    opts.check(&data_path)?;
    Ok((data_path, offset))
}

pub fn load_nrrd(path: &Path, opts: &LoadOptions) -> Result<Volume, VolumeError> {
    let h = parse_header(path)?;
    if h.steps > 1 {
        return super::series::TimeSeries::open(path, opts)?.expect("a 4D NRRD is a series").load_step(0);
    }
    let expected = payload_bytes(path, h.dims, h.dtype, opts)?;
    let (data_path, offset) = data_location(path, &h, opts)?;
    let bytes = match h.encoding {
        NrrdEncoding::Raw => read_payload(&data_path, offset, expected, h.dims)?,
        NrrdEncoding::Gzip => {
            let mut f = File::open(&data_path).map_err(io_err(&data_path))?;
            f.seek(SeekFrom::Start(offset)).map_err(io_err(&data_path))?;
            read_gzip_payload(&data_path, GzDecoder::new(f), expected, h.dims)?
        }
    };
    let dims = h.dims.map(|d| d as usize);
    Volume::new(path, file_stem(path), dims, h.spacing, super::decode(&bytes, h.dtype, h.little))
}

/// Writes a NRRD. A `.nhdr` path writes a detached header and the data beside it (`.raw` or
/// `.raw.gz`).
pub fn save_nrrd(vol: &Volume, path: &Path, encoding: NrrdEncoding) -> Result<(), VolumeError> {
    let ty = match Dtype::of(&vol.data) {
        Dtype::U8 => "uint8",
        Dtype::U16 => "uint16",
        Dtype::F32 => "float",
    };
    let [x, y, z] = dims_u64(vol.dims);
    let [sx, sy, sz] = vol.spacing;
    let enc = match encoding {
        NrrdEncoding::Raw => "raw",
        NrrdEncoding::Gzip => "gzip",
    };
    let mut header = format!(
        "NRRD0004\n# written by voxwarp\ntype: {ty}\ndimension: 3\nsizes: {x} {y} {z}\nspacings: {sx} {sy} {sz}\nencoding: {enc}\nendian: little\n"
    );
    let mut payload = encode_le(&vol.data);
    if encoding == NrrdEncoding::Gzip {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        e.write_all(&payload).map_err(io_err(path))?;
        payload = e.finish().map_err(io_err(path))?;
    }
    let detached = path.extension().is_some_and(|e| e == "nhdr");
    if detached {
        let data_name = format!("{}.raw{}", file_stem(path), if encoding == NrrdEncoding::Gzip { ".gz" } else { "" });
        header.push_str(&format!("data file: {data_name}\n\n"));
        let data_path = path.with_file_name(&data_name);
        std::fs::write(&data_path, payload).map_err(io_err(&data_path))?;
        std::fs::write(path, header).map_err(io_err(path))
    } else {
        header.push('\n');
        let mut bytes = header.into_bytes();
        bytes.extend_from_slice(&payload);
        std::fs::write(path, bytes).map_err(io_err(path))
    }
}
