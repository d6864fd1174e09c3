//! DICOM: a folder holding one series, or one file (a slice, or a multi-frame image such as an
//! enhanced CT or MR). The dicom-rs crates parse and decode; this module puts the slices in
//! space and checks that they make one regular grid.
//!
//! - Slices are sorted by Image Position (Patient) along the slice normal (the row and column
//!   directions' cross product), never by file name. Their spacing comes from those positions,
//!   which is how a gap (a missing slice) or uneven spacing shows; both are refused, naming the
//!   two files either side, since a regular grid drawn over them would misplace every slice
//!   beyond.
//! - Values are the modality LUT's output (Rescale Slope/Intercept: Hounsfield units for CT),
//!   as f32.
//! - Window Center/Width, where present, is kept as [`Volume::window`]: `--tf window` draws it.
//! - Decoded transfer syntaxes: implicit and explicit VR in either byte order, deflate, RLE,
//!   JPEG (baseline and lossless) and JPEG 2000. JPEG-LS is refused by name: its decoder
//!   (CharLS) is a C++ library this build leaves out.

use super::{header_err as bad, io_err, LoadOptions};
use crate::volume::{Volume, VolumeError, VoxelData};
use dicom_dictionary_std::tags;
use dicom_object::{DefaultDicomObject, InMemDicomObject, OpenFileOptions};
use dicom_pixeldata::PixelDecoder;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// How far a slice's spacing may stray from the series' (relative) before it is uneven.
const SPACING_TOLERANCE: f64 = 0.01;
/// Direction cosines and pixel spacings that differ by less than this are the same.
const SAME: f64 = 1e-4;

/// Whether `path` is a DICOM file: "DICM" after the 128-byte preamble.
pub fn is_dicom_file(path: &Path) -> bool {
    use std::io::Read;
    let mut b = [0u8; 132];
    std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut b)).is_ok() && &b[128..] == b"DICM"
}

/// One image plane of the series: frame `frame` of file `file`.
#[derive(Clone, Debug)]
struct Plane {
    file: usize,
    frame: u32,
    /// Image Position (Patient), mm.
    position: Option<[f64; 3]>,
    time: Option<f64>,
}

/// What one file says about its geometry.
struct Header {
    path: PathBuf,
    /// `None` once only the geometry is needed (scanning a series over time).
    obj: Option<DefaultDicomObject>,
    rows: u32,
    columns: u32,
    frames: u32,
    /// Row then column direction cosines.
    orientation: Option<[f64; 6]>,
    /// Row spacing (between rows), then column spacing, mm.
    pixel_spacing: Option<[f64; 2]>,
    slice_spacing: Option<f64>,
    positions: Vec<Option<[f64; 3]>>,
    window: Option<[f64; 2]>,
    series: Option<String>,
    instance: Option<i64>,
    /// Each frame's time: Temporal Position Identifier (0020,0100), else Trigger Time
    /// (0018,1060); per frame, Frame Content's Temporal Position Index (0020,9128).
    temporal: Vec<Option<f64>>,
}

/// Loads a DICOM series folder, or one DICOM file. A series over time gives its first step
/// (see [`open_time`]).
pub fn load_dicom(path: &Path, opts: &LoadOptions) -> Result<Volume, VolumeError> {
    let files = series_files(path, opts, true)?;
    let headers: Vec<Header> = files.par_iter().map(|p| read_header(p)).collect::<Result<_, _>>()?;
    check_same_grid(&headers)?;
    let planes = match time_steps(&headers)? {
        Some(mut steps) => steps.swap_remove(0),
        None => all_planes(&headers),
    };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "dicom".into());
    assemble(path, name, &headers, planes, opts)
}

/// One volume from `planes` (of `headers`' files, which hold their objects).
fn assemble(
    path: &Path,
    name: String,
    headers: &[Header],
    planes: Vec<Plane>,
    opts: &LoadOptions,
) -> Result<Volume, VolumeError> {
    let first = &headers[0];
    let (rows, columns) = (first.rows as usize, first.columns as usize);
    let planes = ordered_planes(path, headers, planes)?;
    let dims = [columns, rows, planes.len()];
    let bytes = super::payload_bytes(path, dims.map(|d| d as u64), super::Dtype::F32, opts)?;
    let slice_spacing = slice_spacing(headers, &planes)?;
    let [dy, dx] = first.pixel_spacing.unwrap_or([1.0, 1.0]);

    let mut data = vec![0f32; bytes as usize / 4];
    let per_slice = rows * columns;
    // Each file decodes once, into its planes' slots.
    let mut slots: Vec<Vec<(u32, &mut [f32])>> = (0..headers.len()).map(|_| Vec::new()).collect();
    for (plane, out) in planes.iter().zip(data.chunks_exact_mut(per_slice)) {
        slots[plane.file].push((plane.frame, out));
    }
    headers
        .par_iter()
        .zip(slots.into_par_iter())
        .filter(|(_, s)| !s.is_empty())
        .try_for_each(|(h, slots)| decode_into(h, per_slice, slots))?;

    let mut vol = Volume::new(path, name, dims, [dx, dy, slice_spacing], VoxelData::F32(data))?;
    vol.window = first.window.map(|[c, w]| [(c - w / 2.0) as f32, (c + w / 2.0) as f32]);
    Ok(vol)
}

/// A DICOM series over time: the planes of each step, as (file, frame), in time order.
#[derive(Clone, Debug)]
pub struct DicomSteps {
    pub steps: Vec<Vec<(PathBuf, u32)>>,
    pub dims: [usize; 3],
    pub spacing: [f64; 3],
}

/// Opens folder or file `path` as a series over time without decoding it: `None` where every
/// slice has its own position (one volume). Only the headers are kept while scanning, so a
/// series larger than memory opens; each step must fit the cap.
pub fn open_time(path: &Path, opts: &LoadOptions) -> Result<Option<DicomSteps>, VolumeError> {
    let files = series_files(path, opts, false)?;
    let headers: Vec<Header> =
        files.par_iter().map(|p| read_header(p).map(|h| Header { obj: None, ..h })).collect::<Result<_, _>>()?;
    check_same_grid(&headers)?;
    let Some(steps) = time_steps(&headers)? else { return Ok(None) };
    let first = &headers[0];
    let planes = ordered_planes(path, &headers, steps[0].clone())?;
    let dims = [first.columns as usize, first.rows as usize, planes.len()];
    super::payload_bytes(path, dims.map(|d| d as u64), super::Dtype::F32, opts)?;
    let [dy, dx] = first.pixel_spacing.unwrap_or([1.0, 1.0]);
    let spacing = [dx, dy, slice_spacing(&headers, &planes)?];
    let steps =
        steps.into_iter().map(|s| s.into_iter().map(|p| (headers[p.file].path.clone(), p.frame)).collect()).collect();
    Ok(Some(DicomSteps { steps, dims, spacing }))
}

/// Reads one step of a series [`open_time`] opened: only its files.
pub fn load_time_step(name: String, planes: &[(PathBuf, u32)], opts: &LoadOptions) -> Result<Volume, VolumeError> {
    let mut files: Vec<PathBuf> = planes.iter().map(|p| p.0.clone()).collect();
    files.sort();
    files.dedup();
    let path = files.first().cloned().ok_or_else(|| bad(Path::new(&name), "a time step without slices"))?;
    let headers: Vec<Header> = files.par_iter().map(|p| read_header(p)).collect::<Result<_, _>>()?;
    check_same_grid(&headers)?;
    let planes: Vec<Plane> = planes
        .iter()
        .map(|(p, frame)| {
            let file = files.binary_search(p).expect("listed");
            let h = &headers[file];
            let f = *frame as usize;
            Plane {
                file,
                frame: *frame,
                position: h.positions.get(f).copied().flatten(),
                time: h.temporal.get(f).copied().flatten(),
            }
        })
        .collect();
    assemble(&path, name, &headers, planes, opts)
}

fn all_planes(h: &[Header]) -> Vec<Plane> {
    h.iter()
        .enumerate()
        .flat_map(|(file, f)| {
            f.positions.iter().zip(&f.temporal).enumerate().map(move |(frame, (&position, &time))| Plane {
                file,
                frame: frame as u32,
                position,
                time,
            })
        })
        .collect()
}

/// Splits the planes into time steps where positions repeat: by each plane's time, every step
/// holding every position once. `None` where no position repeats (or positions are missing).
fn time_steps(h: &[Header]) -> Result<Option<Vec<Vec<Plane>>>, VolumeError> {
    let planes = all_planes(h);
    let Some(n) = normal(&h[0]) else { return Ok(None) };
    let Some(z) =
        planes.iter().map(|p| Some(n.dot(glam::DVec3::from_array(p.position?)))).collect::<Option<Vec<f64>>>()
    else {
        return Ok(None);
    };
    // Positions as integers of a micrometre, so equal positions compare equal.
    let key = |z: f64| (z * 1e3).round() as i64;
    let mut distinct: Vec<i64> = z.iter().map(|&z| key(z)).collect();
    distinct.sort_unstable();
    distinct.dedup();
    if distinct.len() == planes.len() {
        return Ok(None);
    }
    let label = |p: &Plane| name(&h[p.file].path);
    if let Some(p) = planes.iter().find(|p| p.time.is_none()) {
        return Err(VolumeError::Geometry {
            path: h[p.file].path.clone(),
            why: format!(
                "slices repeat positions, and {} has no Temporal Position Identifier or Trigger Time to order them in time",
                label(p)
            ),
        });
    }
    let mut times: Vec<f64> = planes.iter().map(|p| p.time.expect("checked")).collect();
    times.sort_by(f64::total_cmp);
    times.dedup();
    if times.len() > super::series::MAX_STEPS {
        return Err(bad(&h[0].path, format!("{} time steps, more than {}", times.len(), super::series::MAX_STEPS)));
    }
    let mut steps: Vec<Vec<Plane>> = vec![vec![]; times.len()];
    for p in planes {
        let k = times.binary_search_by(|t| t.total_cmp(&p.time.expect("checked"))).expect("listed");
        steps[k].push(p);
    }
    for (k, s) in steps.iter().enumerate() {
        let mut at: Vec<i64> =
            s.iter().map(|p| key(n.dot(glam::DVec3::from_array(p.position.expect("all have one"))))).collect();
        at.sort_unstable();
        at.dedup();
        if at.len() != s.len() || at != distinct {
            let p = &s[0];
            return Err(VolumeError::Geometry {
                path: h[p.file].path.clone(),
                why: format!(
                    "time step {} (time {}, {}) has {} slices at {} positions where the series has {} positions",
                    k + 1,
                    times[k],
                    label(p),
                    s.len(),
                    at.len(),
                    distinct.len()
                ),
            });
        }
    }
    Ok(Some(steps))
}

/// The files of the series: `path` itself, or the DICOM files in folder `path` (by name, so
/// errors name the same file each run; the geometry sorts them).
/// `cap_total`: bound the files' bytes together (one volume); a series over time is bounded
/// per step instead.
fn series_files(path: &Path, opts: &LoadOptions, cap_total: bool) -> Result<Vec<PathBuf>, VolumeError> {
    let path = opts.check(path)?;
    let mut files = vec![];
    if path.is_dir() {
        for e in std::fs::read_dir(path).map_err(io_err(path))? {
            let p = e.map_err(io_err(path))?.path();
            // DICOMDIR indexes a media folder; it holds no image.
            let index = p.file_name().is_some_and(|n| n.eq_ignore_ascii_case("DICOMDIR"));
            if p.is_file() && !index && is_dicom_file(&p) {
                opts.check(&p)?;
                files.push(p);
            }
        }
        if files.is_empty() {
            return Err(bad(path, "no DICOM files (\"DICM\" at byte 128) in this folder"));
        }
    } else {
        files.push(path.to_path_buf());
    }
    let mut total = 0u64;
    for p in &files {
        total += p.metadata().map_err(io_err(p))?.len();
    }
    // The files are read whole before decoding (one file as a series): bound them as the voxels
    // are bound.
    if cap_total && total > opts.max_bytes {
        return Err(VolumeError::TooLarge {
            path: path.to_path_buf(),
            dims: [files.len() as u64, 0, 0],
            bytes: total,
            cap: opts.max_bytes,
        });
    }
    files.sort();
    Ok(files)
}

/// The parser allocates each value at its declared length before reading it, so an 800-byte
/// file claiming a 1 GiB element costs 1 GiB (found by the fuzz target). Every declared length
/// is checked first against the bytes the file holds, walking the meta group and the data set
/// with the crate's lazy reader, which reads headers and skips values. A deflated data set is
/// not walked (its inflated size is unknown here); its meta group is.
fn check_lengths(path: &Path, bytes: &[u8]) -> Result<(), VolumeError> {
    use dicom_encoding::TransferSyntaxIndex;
    use dicom_parser::dataset::lazy_read::LazyDataSetReader;
    use dicom_parser::dataset::LazyDataToken;
    use dicom_parser::StatefulDecode;
    let unreadable = |what: String| bad(path, format!("not a readable DICOM file: {what}"));
    let walk = |region: &[u8], ts: &dicom_encoding::TransferSyntax, meta_only: bool| -> Result<(), VolumeError> {
        let mut r =
            LazyDataSetReader::new_with_ts(std::io::Cursor::new(region), ts).map_err(|e| unreadable(e.to_string()))?;
        while let Some(token) = r.advance() {
            let token = token.map_err(|e| unreadable(e.to_string()))?;
            let (len, tag, pos) = match &token {
                LazyDataToken::LazyValue { header, decoder } => {
                    (header.len.get(), Some(header.tag), decoder.position())
                }
                LazyDataToken::LazyItemValue { len, decoder } => (Some(*len), None, decoder.position()),
                _ => continue,
            };
            if meta_only && tag.is_some_and(|t| t.group() != 2) {
                return Ok(());
            }
            let left = (region.len() as u64).saturating_sub(pos);
            if let Some(len) = len.filter(|&l| u64::from(l) > left) {
                let what = tag.map_or("an item".to_string(), |t| format!("element {t}"));
                return Err(unreadable(format!("{what} claims {len} bytes where {left} are left")));
            }
            token.skip().map_err(|e| unreadable(e.to_string()))?;
        }
        Ok(())
    };
    let meta_bytes = bytes.get(132..).ok_or_else(|| unreadable("shorter than its preamble".into()))?;
    let explicit = dicom_transfer_syntax_registry::entries::EXPLICIT_VR_LITTLE_ENDIAN.erased();
    walk(meta_bytes, &explicit, true)?;
    let meta = dicom_object::meta::FileMetaTable::from_reader(&bytes[128..]).map_err(|e| unreadable(e.to_string()))?;
    let start = 132 + 12 + meta.information_group_length as usize;
    let registry = dicom_transfer_syntax_registry::TransferSyntaxRegistry;
    let (Some(ts), Some(rest)) = (registry.get(meta.transfer_syntax()), bytes.get(start..)) else {
        return Ok(());
    };
    if matches!(ts.codec(), dicom_encoding::transfer_syntax::Codec::Dataset(_)) {
        return Ok(());
    }
    walk(rest, ts, false)
}

fn read_header(path: &Path) -> Result<Header, VolumeError> {
    // The caller bounded the series' bytes: the file is read once, checked, then parsed.
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    check_lengths(path, &bytes)?;
    let obj = OpenFileOptions::new()
        .read_preamble(dicom_object::file::ReadPreamble::Always)
        .from_reader(bytes.as_slice())
        .map_err(|e| bad(path, format!("not a readable DICOM file: {e}")))?;
    let int = |o: &InMemDicomObject, tag| o.get(tag).and_then(|e| e.to_int::<i64>().ok());
    let floats = |o: &InMemDicomObject, tag| o.get(tag).and_then(|e| e.to_multi_float64().ok());
    let rows = int(&obj, tags::ROWS).ok_or_else(|| bad(path, "no Rows (0028,0010): not an image"))?;
    let columns = int(&obj, tags::COLUMNS).ok_or_else(|| bad(path, "no Columns (0028,0011): not an image"))?;
    let frames = int(&obj, tags::NUMBER_OF_FRAMES).unwrap_or(1);
    if rows <= 0 || columns <= 0 || frames <= 0 || rows > 65535 || columns > 65535 || frames > 1 << 20 {
        return Err(bad(path, format!("{columns}×{rows} pixels, {frames} frames")));
    }
    let samples = int(&obj, tags::SAMPLES_PER_PIXEL).unwrap_or(1);
    if samples != 1 {
        return Err(VolumeError::Unsupported {
            path: path.into(),
            msg: format!("{samples} samples per pixel: only grayscale (one sample) images make a volume"),
        });
    }
    if obj.get(tags::PIXEL_DATA).is_none() {
        return Err(bad(path, "no Pixel Data (7FE0,0010)"));
    }
    // Enhanced (multi-frame) images keep geometry in functional groups: shared for all frames,
    // or per frame; a classic image at the top level.
    let group = |o: &InMemDicomObject, seq, tag| {
        o.get(seq).and_then(|s| s.items()).and_then(|i| i.first()).and_then(|item| floats(item, tag))
    };
    let shared = obj.get(tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE).and_then(|s| s.items()).and_then(|i| i.first());
    let per_frame: &[InMemDicomObject] =
        obj.get(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE).and_then(|s| s.items()).unwrap_or(&[]);
    let in_groups = |seq, tag| {
        shared.and_then(|s| group(s, seq, tag)).or_else(|| per_frame.first().and_then(|f| group(f, seq, tag)))
    };
    let orientation = floats(&obj, tags::IMAGE_ORIENTATION_PATIENT)
        .or_else(|| in_groups(tags::PLANE_ORIENTATION_SEQUENCE, tags::IMAGE_ORIENTATION_PATIENT))
        .map(|v| vec6(path, &v))
        .transpose()?;
    let pixel_spacing = floats(&obj, tags::PIXEL_SPACING)
        .or_else(|| in_groups(tags::PIXEL_MEASURES_SEQUENCE, tags::PIXEL_SPACING))
        .map(|v| match v[..] {
            [r, c] if r > 0.0 && c > 0.0 && r.is_finite() && c.is_finite() => Ok([r, c]),
            _ => Err(bad(path, format!("Pixel Spacing {v:?}: two positive values expected"))),
        })
        .transpose()?;
    let slice_spacing = floats(&obj, tags::SPACING_BETWEEN_SLICES)
        .or_else(|| in_groups(tags::PIXEL_MEASURES_SEQUENCE, tags::SPACING_BETWEEN_SLICES))
        .or_else(|| floats(&obj, tags::SLICE_THICKNESS))
        .or_else(|| in_groups(tags::PIXEL_MEASURES_SEQUENCE, tags::SLICE_THICKNESS))
        .and_then(|v| v.first().copied())
        .filter(|s| *s > 0.0 && s.is_finite());
    let position = |v: Option<Vec<f64>>| -> Result<Option<[f64; 3]>, VolumeError> {
        match v.as_deref() {
            None => Ok(None),
            Some(&[x, y, z]) if [x, y, z].iter().all(|c| c.is_finite()) => Ok(Some([x, y, z])),
            Some(v) => Err(bad(path, format!("Image Position (Patient) {v:?}: three finite values expected"))),
        }
    };
    let positions = if frames == 1 {
        vec![position(floats(&obj, tags::IMAGE_POSITION_PATIENT).or_else(|| {
            per_frame.first().and_then(|f| group(f, tags::PLANE_POSITION_SEQUENCE, tags::IMAGE_POSITION_PATIENT))
        }))?]
    } else if per_frame.len() == frames as usize {
        per_frame
            .iter()
            .map(|f| position(group(f, tags::PLANE_POSITION_SEQUENCE, tags::IMAGE_POSITION_PATIENT)))
            .collect::<Result<_, _>>()?
    } else {
        vec![None; frames as usize]
    };
    let window = floats(&obj, tags::WINDOW_CENTER)
        .zip(floats(&obj, tags::WINDOW_WIDTH))
        .or_else(|| {
            in_groups(tags::FRAME_VOILUT_SEQUENCE, tags::WINDOW_CENTER)
                .zip(in_groups(tags::FRAME_VOILUT_SEQUENCE, tags::WINDOW_WIDTH))
        })
        .and_then(|(c, w)| Some([*c.first()?, *w.first()?]))
        .filter(|[c, w]| c.is_finite() && w.is_finite() && *w >= 1.0);
    let series = obj.get(tags::SERIES_INSTANCE_UID).and_then(|e| e.to_str().ok()).map(|s| s.trim().to_string());
    let instance = int(&obj, tags::INSTANCE_NUMBER);
    let first = |o: &InMemDicomObject, tag| floats(o, tag).and_then(|v| v.first().copied()).filter(|t| t.is_finite());
    let classic = first(&obj, tags::TEMPORAL_POSITION_IDENTIFIER).or_else(|| first(&obj, tags::TRIGGER_TIME));
    let temporal = if per_frame.len() == frames as usize {
        per_frame
            .iter()
            .map(|f| {
                f.get(tags::FRAME_CONTENT_SEQUENCE)
                    .and_then(|s| s.items())
                    .and_then(|i| i.first())
                    .and_then(|item| first(item, tags::TEMPORAL_POSITION_INDEX))
                    .or(classic)
            })
            .collect()
    } else {
        vec![classic; frames as usize]
    };
    Ok(Header {
        path: path.to_path_buf(),
        rows: rows as u32,
        columns: columns as u32,
        frames: frames as u32,
        orientation,
        pixel_spacing,
        slice_spacing,
        positions,
        window,
        series,
        instance,
        temporal,
        obj: Some(obj),
    })
}

fn vec6(path: &Path, v: &[f64]) -> Result<[f64; 6], VolumeError> {
    let o: [f64; 6] =
        v.try_into().map_err(|_| bad(path, format!("Image Orientation (Patient) has {} values, not 6", v.len())))?;
    let (r, c) = (glam::DVec3::new(o[0], o[1], o[2]), glam::DVec3::new(o[3], o[4], o[5]));
    if !(r.is_finite() && c.is_finite()) || (r.length() - 1.0).abs() > 0.01 || (c.length() - 1.0).abs() > 0.01 {
        return Err(bad(path, format!("Image Orientation (Patient) {o:?}: two unit vectors expected")));
    }
    if r.dot(c).abs() > 0.01 {
        return Err(bad(path, format!("Image Orientation (Patient) {o:?}: rows and columns are not perpendicular")));
    }
    Ok(o)
}

/// Every file must share the first's size, orientation, pixel spacing and series.
fn check_same_grid(h: &[Header]) -> Result<(), VolumeError> {
    let first = &h[0];
    let near = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= SAME * x.abs().max(1.0));
    for f in &h[1..] {
        let why = if (f.rows, f.columns) != (first.rows, first.columns) {
            format!("{}×{} pixels where {} has {}×{}", f.columns, f.rows, name(&first.path), first.columns, first.rows)
        } else if !match (f.orientation, first.orientation) {
            (Some(a), Some(b)) => near(&a, &b),
            (a, b) => a.is_none() && b.is_none(),
        } {
            format!(
                "Image Orientation (Patient) {:?} where {} has {:?}",
                f.orientation,
                name(&first.path),
                first.orientation
            )
        } else if !match (f.pixel_spacing, first.pixel_spacing) {
            (Some(a), Some(b)) => near(&a, &b),
            (a, b) => a.is_none() && b.is_none(),
        } {
            format!("Pixel Spacing {:?} where {} has {:?}", f.pixel_spacing, name(&first.path), first.pixel_spacing)
        } else if f.series != first.series {
            format!("Series Instance UID {:?} where {} has {:?}", f.series, name(&first.path), first.series)
        } else {
            continue;
        };
        return Err(VolumeError::MixedSeries { path: f.path.clone(), why });
    }
    Ok(())
}

fn name(p: &Path) -> String {
    p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// The series' planes in space order: along the slice normal where every plane has a position,
/// else (one multi-frame file, or files without positions) by Instance Number and frame.
fn ordered_planes(path: &Path, h: &[Header], mut planes: Vec<Plane>) -> Result<Vec<Plane>, VolumeError> {
    if let (Some(n), true) = (normal(&h[0]), planes.iter().all(|p| p.position.is_some())) {
        let key = |p: &Plane| n.dot(glam::DVec3::from_array(p.position.expect("all have one")));
        planes.sort_by(|a, b| key(a).total_cmp(&key(b)));
    } else if h.len() > 1 {
        if h.iter().any(|f| f.instance.is_none()) {
            return Err(bad(path, "files without Image Position (Patient) or Instance Number: their order is unknown"));
        }
        planes.sort_by_key(|p| (h[p.file].instance, p.frame));
    }
    Ok(planes)
}

fn normal(h: &Header) -> Option<glam::DVec3> {
    let o = h.orientation?;
    Some(glam::DVec3::new(o[0], o[1], o[2]).cross(glam::DVec3::new(o[3], o[4], o[5])))
}

/// The spacing between sorted planes, from their positions: every step must be the median
/// step, within [`SPACING_TOLERANCE`]. Without positions: the header's slice spacing, else 1.
fn slice_spacing(h: &[Header], planes: &[Plane]) -> Result<f64, VolumeError> {
    let n = normal(&h[0]);
    let at = |p: &Plane| Some(n?.dot(glam::DVec3::from_array(p.position?)));
    let Some(z) = planes.iter().map(at).collect::<Option<Vec<f64>>>() else {
        return Ok(h[0].slice_spacing.unwrap_or(1.0));
    };
    if z.len() < 2 {
        return Ok(h[0].slice_spacing.unwrap_or(1.0));
    }
    let steps: Vec<f64> = z.windows(2).map(|w| w[1] - w[0]).collect();
    let mut sorted = steps.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let label = |p: &Plane| {
        let f = &h[p.file];
        if f.frames > 1 {
            format!("{} frame {}", name(&f.path), p.frame + 1)
        } else {
            name(&f.path)
        }
    };
    for (i, &s) in steps.iter().enumerate() {
        let (a, b) = (&planes[i], &planes[i + 1]);
        if s < 1e-3 {
            return Err(VolumeError::Geometry {
                path: h[b.file].path.clone(),
                why: format!("{} and {} lie at the same position along the slice normal", label(a), label(b)),
            });
        }
        if (s - median).abs() > SPACING_TOLERANCE * median {
            let missing = (s / median).round() - 1.0;
            let why = if missing >= 1.0 && (s - (missing + 1.0) * median).abs() <= SPACING_TOLERANCE * median {
                format!(
                    "a gap: {} slice(s) missing between {} and {} ({s:.3} mm apart, the series steps {median:.3} mm)",
                    missing as u64,
                    label(a),
                    label(b)
                )
            } else {
                format!(
                    "uneven spacing: {} and {} are {s:.3} mm apart, the series steps {median:.3} mm",
                    label(a),
                    label(b)
                )
            };
            return Err(VolumeError::Geometry { path: h[b.file].path.clone(), why });
        }
    }
    Ok(median)
}

/// Decodes file `h` and copies each wanted frame (modality LUT applied) into its slot.
fn decode_into(h: &Header, per_slice: usize, slots: Vec<(u32, &mut [f32])>) -> Result<(), VolumeError> {
    let obj = h.obj.as_ref().ok_or_else(|| bad(&h.path, "read for its geometry only"))?;
    let ts = obj.meta().transfer_syntax().trim_end_matches('\0').to_string();
    let decoded = obj.decode_pixel_data().map_err(|e| VolumeError::Unsupported {
        path: h.path.clone(),
        msg: format!("pixel data in transfer syntax {} ({ts}): {e}", syntax_name(&ts)),
    })?;
    let rescale = decoded.rescale().map_err(|e| bad(&h.path, format!("Rescale Slope/Intercept: {e}")))?.to_vec();
    let signed = decoded.pixel_representation() == dicom_pixeldata::PixelRepresentation::Signed;
    let stored = decoded.bits_stored();
    for (frame, out) in slots {
        let r =
            rescale.get(frame as usize).or(rescale.first()).copied().unwrap_or(dicom_pixeldata::Rescale::new(1.0, 0.0));
        if decoded.bits_allocated() == 16 && (1..=16).contains(&stored) {
            let bytes = decoded.frame_data(frame).map_err(|e| bad(&h.path, format!("frame {}: {e}", frame + 1)))?;
            if bytes.len() != 2 * per_slice {
                return Err(too_short(h, per_slice, bytes.len() / 2));
            }
            convert16(bytes, stored, signed, r, out);
            continue;
        }
        // Other depths (8, 32 bits): the crate's modality LUT.
        let v: Vec<f32> = decoded
            .to_vec_frame(frame)
            .map_err(|e| bad(&h.path, format!("frame {}: cannot convert the pixels: {e}", frame + 1)))?;
        if v.len() != per_slice {
            return Err(too_short(h, per_slice, v.len()));
        }
        out.copy_from_slice(&v);
    }
    Ok(())
}

fn too_short(h: &Header, want: usize, found: usize) -> VolumeError {
    VolumeError::SizeMismatch {
        path: h.path.clone(),
        dims: [h.columns as u64, h.rows as u64, 1],
        expected: want as u64 * 4,
        found: found as u64 * 4,
    }
}

/// 16-bit samples (decoded to little-endian) through the modality LUT: the low `stored` bits,
/// sign-extended when `signed` (the bits above may hold overlays), then slope and intercept in
/// f64. The same values as the crate's LUT path, without a table per frame or a copy.
fn convert16(bytes: &[u8], stored: u16, signed: bool, r: dicom_pixeldata::Rescale, out: &mut [f32]) {
    let shift = 16 - stored as u32;
    let mask = (u32::from(u16::MAX) >> shift) as u16;
    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
        let u = u16::from_le_bytes([c[0], c[1]]);
        let v = if signed { f64::from(((u << shift) as i16) >> shift) } else { f64::from(u & mask) };
        *o = (v * r.slope + r.intercept) as f32;
    }
}

fn syntax_name(uid: &str) -> &'static str {
    match uid {
        "1.2.840.10008.1.2" => "Implicit VR Little Endian",
        "1.2.840.10008.1.2.1" => "Explicit VR Little Endian",
        "1.2.840.10008.1.2.2" => "Explicit VR Big Endian",
        "1.2.840.10008.1.2.1.99" => "Deflated Explicit VR Little Endian",
        "1.2.840.10008.1.2.5" => "RLE Lossless",
        "1.2.840.10008.1.2.4.80" => "JPEG-LS Lossless",
        "1.2.840.10008.1.2.4.81" => "JPEG-LS Near-Lossless",
        "1.2.840.10008.1.2.4.90" => "JPEG 2000 Lossless",
        "1.2.840.10008.1.2.4.91" => "JPEG 2000",
        "1.2.840.10008.1.2.4.50" => "JPEG Baseline",
        "1.2.840.10008.1.2.4.57" | "1.2.840.10008.1.2.4.70" => "JPEG Lossless",
        _ => "unknown",
    }
}

/// Writes `vol` as a classic CT-like series, one file per slice (`slice_NNNN.dcm`), u16 with
/// Rescale Slope 1 and Intercept `intercept` (values rounded), axial, at `origin` (mm). For
/// tests and benchmarks: geometry known by construction.
pub fn save_dicom_series(vol: &Volume, dir: &Path, intercept: f64) -> Result<Vec<PathBuf>, VolumeError> {
    write_slices(vol, dir, intercept, None)
}

/// Writes `steps` as one series over time: step k's slices carry Temporal Position Identifier
/// k + 1, and are named `slice_ZZZZ_tK.dcm`, so names sort by position, not by time.
pub fn save_dicom_time_series(steps: &[Volume], dir: &Path, intercept: f64) -> Result<Vec<PathBuf>, VolumeError> {
    let mut out = vec![];
    for (k, v) in steps.iter().enumerate() {
        out.extend(write_slices(v, dir, intercept, Some((k, steps.len())))?);
    }
    Ok(out)
}

fn write_slices(
    vol: &Volume,
    dir: &Path,
    intercept: f64,
    time: Option<(usize, usize)>,
) -> Result<Vec<PathBuf>, VolumeError> {
    use dicom_core::{DataElement, PrimitiveValue, VR};
    use dicom_object::meta::FileMetaTableBuilder;
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let [nx, ny, nz] = vol.dims;
    let series = "1.2.826.0.1.3680043.10.1429.1.1";
    let mut out = vec![];
    for z in 0..nz {
        let px: Vec<u16> = (0..ny * nx)
            .map(|i| (vol.data.raw(vol.index(i % nx, i / nx, z)) as f64 - intercept).round().clamp(0.0, 65535.0) as u16)
            .collect();
        let mut obj = InMemDicomObject::new_empty();
        let mut put = |tag, vr, v: PrimitiveValue| {
            obj.put(DataElement::new(tag, vr, v));
        };
        let ds = |v: f64| format!("{v}");
        let instance = match time {
            Some((k, _)) => format!("{series}.{}.{}", k + 1, z + 1),
            None => format!("{series}.{}", z + 1),
        };
        put(tags::SOP_CLASS_UID, VR::UI, "1.2.840.10008.5.1.4.1.1.2".into());
        put(tags::SOP_INSTANCE_UID, VR::UI, instance.as_str().into());
        put(tags::MODALITY, VR::CS, "CT".into());
        put(tags::SERIES_INSTANCE_UID, VR::UI, series.into());
        put(tags::INSTANCE_NUMBER, VR::IS, format!("{}", z + 1).as_str().into());
        let pos = [-(nx as f64) * vol.spacing[0] / 2.0, -(ny as f64) * vol.spacing[1] / 2.0, z as f64 * vol.spacing[2]];
        put(tags::IMAGE_POSITION_PATIENT, VR::DS, PrimitiveValue::Strs(pos.iter().map(|&v| ds(v)).collect()));
        put(
            tags::IMAGE_ORIENTATION_PATIENT,
            VR::DS,
            PrimitiveValue::Strs(["1", "0", "0", "0", "1", "0"].map(String::from).into_iter().collect()),
        );
        put(
            tags::PIXEL_SPACING,
            VR::DS,
            PrimitiveValue::Strs([ds(vol.spacing[1]), ds(vol.spacing[0])].into_iter().collect()),
        );
        put(tags::SLICE_THICKNESS, VR::DS, ds(vol.spacing[2]).as_str().into());
        put(tags::SAMPLES_PER_PIXEL, VR::US, PrimitiveValue::from(1u16));
        put(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2".into());
        put(tags::ROWS, VR::US, PrimitiveValue::from(ny as u16));
        put(tags::COLUMNS, VR::US, PrimitiveValue::from(nx as u16));
        put(tags::BITS_ALLOCATED, VR::US, PrimitiveValue::from(16u16));
        put(tags::BITS_STORED, VR::US, PrimitiveValue::from(16u16));
        put(tags::HIGH_BIT, VR::US, PrimitiveValue::from(15u16));
        put(tags::PIXEL_REPRESENTATION, VR::US, PrimitiveValue::from(0u16));
        put(tags::RESCALE_INTERCEPT, VR::DS, ds(intercept).as_str().into());
        put(tags::RESCALE_SLOPE, VR::DS, "1".into());
        if let Some((k, n)) = time {
            put(tags::TEMPORAL_POSITION_IDENTIFIER, VR::IS, format!("{}", k + 1).as_str().into());
            put(tags::NUMBER_OF_TEMPORAL_POSITIONS, VR::IS, format!("{n}").as_str().into());
        }
        put(tags::PIXEL_DATA, VR::OW, PrimitiveValue::U16(px.into()));
        let meta = FileMetaTableBuilder::new()
            .transfer_syntax("1.2.840.10008.1.2.1")
            .media_storage_sop_class_uid("1.2.840.10008.5.1.4.1.1.2")
            .media_storage_sop_instance_uid(instance.as_str())
            .build()
            .map_err(|e| bad(dir, format!("file meta: {e}")))?;
        let p = match time {
            Some((k, _)) => dir.join(format!("slice_{:04}_t{k}.dcm", z + 1)),
            None => dir.join(format!("slice_{:04}.dcm", z + 1)),
        };
        obj.with_exact_meta(meta).write_to_file(&p).map_err(|e| bad(&p, format!("cannot write: {e}")))?;
        out.push(p);
    }
    Ok(out)
}
