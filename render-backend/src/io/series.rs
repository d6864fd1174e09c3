//! Time-varying volumes: a 4D NRRD (`sizes: X Y Z T`, time last), a 4D NIfTI-1 (dim[4] = T),
//! a numbered raw series (`name_%04d.raw`, numbered from 0 or 1 without gaps, with one sidecar
//! `name.json`), or a DICOM series whose slices repeat their positions over time (see
//! [`super::dicom::open_time`]). A step is read on its own: only its bytes (a gzip stream is decompressed up to
//! it), so a series far larger than memory plays through a bounded window of steps.

use super::{decode, file_stem, header_err, io_err, payload_bytes, Dtype, LoadOptions};
use crate::volume::{Volume, VolumeError};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// The most steps a series may have (a raw series is listed file by file).
pub const MAX_STEPS: usize = 100_000;

#[derive(Clone, Debug)]
enum Steps {
    /// One file: step k's voxels at `offset + k · step_bytes`. A `gzip` stream starts at
    /// `offset` in the file (NRRD), or at 0 with `offset` in the stream (NIfTI, `in_stream`).
    Packed { path: PathBuf, offset: u64, gzip: bool, in_stream: bool },
    /// One raw file per step.
    Files(Vec<PathBuf>),
    /// DICOM: each step's (file, frame) planes.
    Dicom { steps: Vec<Vec<(PathBuf, u32)>>, opts: LoadOptions },
}

/// A volume over time, opened but not read.
#[derive(Clone, Debug)]
pub struct TimeSeries {
    pub name: String,
    pub steps: usize,
    pub dims: [usize; 3],
    pub spacing: [f64; 3],
    dtype: Dtype,
    little: bool,
    source: Steps,
}

impl TimeSeries {
    /// The series `spec` names, `None` for a volume that does not vary over time.
    pub fn open(spec: &Path, opts: &LoadOptions) -> Result<Option<Self>, VolumeError> {
        let text = spec.to_string_lossy();
        let lower = text.to_lowercase();
        if text.contains('%') && lower.ends_with(".raw") {
            return numbered_raw(spec, opts).map(Some);
        }
        if spec.is_dir() || lower.ends_with(".dcm") || super::is_dicom_file(spec) {
            let Some(d) = super::dicom::open_time(spec, opts)? else { return Ok(None) };
            return Ok(Some(Self {
                name: file_stem(spec),
                steps: d.steps.len(),
                dims: d.dims,
                spacing: d.spacing,
                dtype: Dtype::F32,
                little: true,
                source: Steps::Dicom { steps: d.steps, opts: opts.clone() },
            }));
        }
        if !spec.is_file() {
            return Ok(None);
        }
        let path = opts.check(spec)?;
        if lower.ends_with(".nrrd") || lower.ends_with(".nhdr") {
            let h = super::nrrd::parse_header(path)?;
            if h.steps <= 1 {
                return Ok(None);
            }
            let (data, offset) = super::nrrd::data_location(path, &h, opts)?;
            let gzip = h.encoding == super::NrrdEncoding::Gzip;
            let source = Steps::Packed { path: data, offset, gzip, in_stream: false };
            return Self::packed(path, h.dims, h.steps, h.spacing, h.dtype, h.little, source, opts).map(Some);
        }
        if lower.ends_with(".nii") || lower.ends_with(".nii.gz") {
            let gzip = lower.ends_with(".gz");
            let mut head = [0u8; super::nifti::HEADER_BYTES];
            let file = File::open(path).map_err(io_err(path))?;
            let read = if gzip {
                flate2::read::GzDecoder::new(file).read_exact(&mut head)
            } else {
                (&file).read_exact(&mut head)
            };
            read.map_err(|_| header_err(path, "shorter than a NIfTI-1 header"))?;
            let h = super::nifti::parse(path, &head)?;
            if h.steps <= 1 {
                return Ok(None);
            }
            let source = Steps::Packed { path: path.to_path_buf(), offset: h.vox_offset, gzip, in_stream: gzip };
            return Self::packed(path, h.dims, h.steps, h.spacing, h.dtype, h.little, source, opts).map(Some);
        }
        Ok(None)
    }

    #[allow(clippy::too_many_arguments)]
    fn packed(
        path: &Path,
        dims: [u64; 3],
        steps: u64,
        spacing: [f64; 3],
        dtype: Dtype,
        little: bool,
        source: Steps,
        opts: &LoadOptions,
    ) -> Result<Self, VolumeError> {
        let Steps::Packed { path: data, offset, gzip, .. } = &source else { unreachable!("packed sources only") };
        let (data, offset, gzip) = (data.clone(), *offset, *gzip);
        if steps as usize > MAX_STEPS {
            return Err(header_err(path, format!("{steps} time steps, more than the {MAX_STEPS} allowed")));
        }
        // One step must fit the cap; the whole series need not.
        let step_bytes = payload_bytes(path, dims, dtype, opts)?;
        if !gzip {
            let len = data.metadata().map_err(io_err(&data))?.len();
            let expected = step_bytes.checked_mul(steps).and_then(|b| b.checked_add(offset));
            if expected != Some(len) {
                return Err(VolumeError::SizeMismatch {
                    path: data,
                    dims,
                    expected: step_bytes.saturating_mul(steps),
                    found: len.saturating_sub(offset),
                });
            }
        }
        Ok(Self {
            name: file_stem(path),
            steps: steps as usize,
            dims: dims.map(|d| d as usize),
            spacing,
            dtype,
            little,
            source,
        })
    }

    fn step_bytes(&self) -> u64 {
        self.dims.iter().map(|&d| d as u64).product::<u64>() * self.dtype.size()
    }

    /// Reads step `k` (of `0..steps`) alone.
    pub fn load_step(&self, k: usize) -> Result<Volume, VolumeError> {
        if k >= self.steps {
            return Err(VolumeError::Unsupported {
                path: self.path().into(),
                msg: format!("time step {k} of a series of {}", self.steps),
            });
        }
        let n = self.step_bytes();
        let dims64 = self.dims.map(|d| d as u64);
        let (path, bytes) = match &self.source {
            Steps::Dicom { steps, opts } => {
                return super::dicom::load_time_step(format!("{}@{k}", self.name), &steps[k], opts);
            }
            Steps::Files(files) => {
                let p = &files[k];
                (p.clone(), super::read_payload(p, 0, n, dims64)?)
            }
            Steps::Packed { path, offset, gzip: false, .. } => {
                let mut f = File::open(path).map_err(io_err(path))?;
                f.seek(SeekFrom::Start(offset + k as u64 * n)).map_err(io_err(path))?;
                let mut buf = vec![0u8; n as usize];
                f.read_exact(&mut buf).map_err(io_err(path))?;
                (path.clone(), buf)
            }
            Steps::Packed { path, offset, gzip: true, in_stream } => {
                let mut f = File::open(path).map_err(io_err(path))?;
                let skip = if *in_stream {
                    offset + k as u64 * n
                } else {
                    f.seek(SeekFrom::Start(*offset)).map_err(io_err(path))?;
                    k as u64 * n
                };
                let mut r = flate2::read::GzDecoder::new(f);
                let gz = |e: std::io::Error| VolumeError::Gzip { path: path.clone(), msg: e.to_string() };
                let skipped = std::io::copy(&mut (&mut r).take(skip), &mut std::io::sink()).map_err(gz)?;
                if skipped < skip {
                    return Err(VolumeError::Truncated { path: path.clone(), expected: skip + n, found: skipped });
                }
                let mut buf = Vec::with_capacity(n as usize);
                r.take(n).read_to_end(&mut buf).map_err(gz)?;
                if (buf.len() as u64) < n {
                    return Err(VolumeError::Truncated {
                        path: path.clone(),
                        expected: skip + n,
                        found: skip + buf.len() as u64,
                    });
                }
                (path.clone(), buf)
            }
        };
        let name = format!("{}@{k}", self.name);
        Volume::new(path, name, self.dims, self.spacing, decode(&bytes, self.dtype, self.little))
    }

    fn path(&self) -> &Path {
        match &self.source {
            Steps::Packed { path, .. } => path,
            Steps::Files(f) => &f[0],
            Steps::Dicom { steps, .. } => &steps[0][0].0,
        }
    }
}

/// `dir/name_%04d.raw`: the files from 0 (or 1) up to the first missing number, sharing the
/// sidecar `dir/name.json` (the pattern without its number and the separator before it).
fn numbered_raw(pattern: &Path, opts: &LoadOptions) -> Result<TimeSeries, VolumeError> {
    let name = pattern.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let bad = |m: String| header_err(pattern, m);
    let at = name.find('%').ok_or_else(|| bad("no %d in the pattern".into()))?;
    let rest = &name[at + 1..];
    let digits = rest.find('d').ok_or_else(|| bad("the pattern's % is not %d or %0Nd".into()))?;
    let width: usize = if digits == 0 {
        0
    } else {
        rest[..digits].trim_start_matches('0').parse().map_err(|_| bad("the pattern's width is not a number".into()))?
    };
    if width > 9 || rest[digits + 1..].contains('%') {
        return Err(bad("one %0Nd with N at most 9".into()));
    }
    let (before, after) = (&name[..at], &rest[digits + 1..]);
    let dir = pattern.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let file = |k: usize| dir.join(format!("{before}{k:0width$}{after}"));
    let first = if file(0).is_file() { 0 } else { 1 };
    let mut files = vec![];
    while files.len() < MAX_STEPS && file(first + files.len()).is_file() {
        let p = file(first + files.len());
        opts.check(&p)?;
        files.push(p);
    }
    if files.is_empty() {
        return Err(bad(format!("no file {} (nor from 1)", file(0).display())));
    }
    let stem = before.trim_end_matches(['_', '-', '.']);
    let side = dir.join(format!("{stem}.json"));
    let (dims, dtype, spacing, little) = super::raw::read_sidecar(&side, opts)?;
    let n = payload_bytes(pattern, dims, dtype, opts)?;
    for p in &files {
        let len = p.metadata().map_err(io_err(p))?.len();
        if len != n {
            return Err(VolumeError::SizeMismatch { path: p.clone(), dims, expected: n, found: len });
        }
    }
    Ok(TimeSeries {
        name: stem.to_string(),
        steps: files.len(),
        dims: dims.map(|d| d as usize),
        spacing,
        dtype,
        little,
        source: Steps::Files(files),
    })
}

/// Writes `steps` (equal dims and type) as a 4D NRRD, raw encoding, time last.
pub fn save_nrrd_series(steps: &[Volume], path: &Path) -> Result<(), VolumeError> {
    let v = steps.first().ok_or_else(|| header_err(path, "no steps to write"))?;
    if steps.iter().any(|s| s.dims != v.dims || s.data.dtype() != v.data.dtype()) {
        return Err(header_err(path, "every step must share dims and type"));
    }
    let ty = match Dtype::of(&v.data) {
        Dtype::U8 => "uint8",
        Dtype::U16 => "uint16",
        Dtype::F32 => "float",
    };
    let [x, y, z] = v.dims;
    let [sx, sy, sz] = v.spacing;
    let mut bytes = format!(
        "NRRD0004\n# written by voxwarp\ntype: {ty}\ndimension: 4\nsizes: {x} {y} {z} {}\nspacings: {sx} {sy} {sz} 1\nkinds: space space space time\nencoding: raw\nendian: little\n\n",
        steps.len()
    )
    .into_bytes();
    for s in steps {
        bytes.extend_from_slice(&super::encode_le(&s.data));
    }
    std::fs::write(path, bytes).map_err(io_err(path))
}
