//! DICOM series and files: real samples (pydicom's and pydicom-data's) load with the geometry
//! their headers state, every transfer syntax the crates decode gives the same voxels, and a
//! generated series with known geometry is sorted in space, its gaps and mixed files refused by
//! name.

use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::tags;
use render_backend::io::{self, LoadOptions};
use render_backend::{TransferFunction, Volume, VolumeError, VoxelData};
use std::path::{Path, PathBuf};
use voxwarp_tests::{dicom_samples, scratch_dir};

fn load(p: &Path) -> Result<Volume, VolumeError> {
    io::load_file(p, &LoadOptions::default())
}

fn voxels(v: &Volume) -> &[f32] {
    match &v.data {
        VoxelData::F32(d) => d,
        other => panic!("DICOM values are f32 (modality LUT applied), got {}", other.dtype()),
    }
}

fn near(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-6 * b.abs().max(1.0)
}

/// CT_small: one 128² axial slice; Pixel Spacing 0.661468, Slice Thickness 5; Rescale
/// Intercept −1024. The sums were read with pydicom 3.0.2 from the raw Pixel Data (int16)
/// plus the intercept, independently of dicom-rs.
#[test]
fn ct_small_loads_in_hounsfield_units_with_its_header_geometry() {
    let Some(d) = dicom_samples() else { return };
    let v = load(&d.join("pydicom/data/test_files/CT_small.dcm")).unwrap();
    assert_eq!(v.dims, [128, 128, 1]);
    assert!(near(v.spacing[0], 0.661468) && near(v.spacing[1], 0.661468), "{:?}", v.spacing);
    assert!(near(v.spacing[2], 5.0), "one slice: the thickness, {:?}", v.spacing);
    let px = voxels(&v);
    assert_eq!(px.iter().map(|&x| x as f64).sum::<f64>(), -1_950_906.0);
    assert_eq!(v.value_range, [-896.0, 1167.0]);
    // Row 0 first, columns fastest: pixel (0, 0), then (0, 1) of the second row.
    assert_eq!((px[0], px[128]), (-849.0, -838.0));
}

/// MR_small in every transfer syntax pydicom ships it in: the decodable ones give the very
/// voxels of the explicit little-endian file; JPEG-LS is refused with its name.
#[test]
fn mr_small_is_the_same_in_every_decodable_transfer_syntax() {
    let Some(d) = dicom_samples() else { return };
    let dir = d.join("pydicom/data/test_files");
    let base = load(&dir.join("MR_small.dcm")).unwrap();
    assert_eq!(base.dims, [64, 64, 1]);
    assert!(near(base.spacing[0], 0.3125) && near(base.spacing[2], 0.8), "{:?}", base.spacing);
    assert_eq!(voxels(&base).iter().map(|&x| x as f64).sum::<f64>(), 2_125_338.0, "pydicom's sum");
    // MR_small's Window Center 600 / Width 1600.
    assert_eq!(base.window, Some([-200.0, 1400.0]));
    for f in [
        "MR_small_implicit",
        "MR_small_bigendian",
        "MR_small_expb",
        "MR_small_RLE",
        "MR_small_jp2klossless",
        "MR_small_padded",
    ] {
        let v = load(&dir.join(format!("{f}.dcm"))).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!((v.dims, v.spacing), (base.dims, base.spacing), "{f}");
        assert!(voxels(&v) == voxels(&base), "{f}: voxels differ from MR_small.dcm");
    }
    let e = load(&dir.join("MR_small_jpeg_ls_lossless.dcm")).unwrap_err().to_string();
    assert!(e.contains("JPEG-LS Lossless") && e.contains("1.2.840.10008.1.2.4.80"), "{e}");
}

/// emri_small: a 10-frame enhanced MR with no positions and no pixel spacing: frames in file
/// order, Spacing Between Slices 1.2 along z, and 1 in-plane (unknown there).
#[test]
fn a_multi_frame_mr_loads_its_frames_as_slices_in_every_decodable_syntax() {
    let Some(d) = dicom_samples() else { return };
    let dir = d.join("data_store/data");
    let base = load(&dir.join("emri_small.dcm")).unwrap();
    assert_eq!(base.dims, [64, 64, 10]);
    assert_eq!(base.spacing, [1.0, 1.0, 1.2]);
    let px = voxels(&base);
    assert_eq!(px.iter().map(|&x| x as f64).sum::<f64>(), 4_493_276.0, "pydicom's sum");
    assert_eq!(&px[2 * 4096..2 * 4096 + 4], &[39.0, 60.0, 37.0, 28.0], "frame 3 is slice 3");
    for f in ["emri_small_RLE", "emri_small_big_endian", "emri_small_jpeg_2k_lossless"] {
        let v = load(&dir.join(format!("{f}.dcm"))).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!((v.dims, v.spacing), (base.dims, base.spacing), "{f}");
        assert!(voxels(&v) == px, "{f}: voxels differ from emri_small.dcm");
    }
    let e = load(&dir.join("emri_small_jpeg_ls_lossless.dcm")).unwrap_err().to_string();
    assert!(e.contains("JPEG-LS"), "{e}");
}

/// eCT_Supplemental: an enhanced CT of two 512² frames whose geometry lives in functional
/// groups: shared Pixel Spacing 0.388672, orientation rows along −x, and per-frame positions
/// at z = −159 and −149. The slice normal (−x × y) is −z, so in space order the second frame
/// comes first, 10 mm from the other. The window (centre 49, width 102) is the shared
/// Frame VOI LUT's.
#[test]
fn an_enhanced_ct_takes_its_geometry_from_the_functional_groups() {
    let Some(d) = dicom_samples() else { return };
    let path = d.join("data_store/data/eCT_Supplemental.dcm");
    let v = load(&path).unwrap();
    assert_eq!(v.dims, [512, 512, 2]);
    assert!(near(v.spacing[0], 0.388672) && near(v.spacing[1], 0.388672), "{:?}", v.spacing);
    assert!(near(v.spacing[2], 10.0), "from the positions: {:?}", v.spacing);
    assert_eq!(v.window, Some([-2.0, 100.0]));
    // pydicom's raw frame sums (u16), less the intercept (−1024) per pixel.
    let n = 512 * 512;
    let sum = |s: &[f32]| s.iter().map(|&x| x as f64).sum::<f64>();
    let px = voxels(&v);
    assert_eq!(sum(&px[..n]), 98_423_405.0 - 1024.0 * n as f64, "slice 0 is frame 2");
    assert_eq!(sum(&px[n..]), 100_826_003.0 - 1024.0 * n as f64, "slice 1 is frame 1");
    // `--tf window` ramps across that window, in the volume's normalized values.
    let tf = TransferFunction::for_volume("window", &v).unwrap();
    let (s, o) = v.normalization();
    let x = |hu: f32| hu * s + o;
    assert_eq!(tf.eval(x(-40.0))[3], 0.0, "below the window: clear");
    assert!((tf.eval(x(49.0))[3] - 0.25).abs() < 0.01, "mid-window: {:?}", tf.eval(x(49.0)));
    assert!((tf.eval(x(400.0))[3] - 0.5).abs() < 1e-6, "above: {:?}", tf.eval(x(400.0)));
}

/// A volume of whole HU values with a known pattern, 20 × 12 × 9 at 0.7 × 1.25 × 2.5 mm.
fn pattern() -> Volume {
    let dims = [20, 12, 9];
    let data = (0..20 * 12 * 9).map(|i| ((i * 37) % 3000) as f32 - 1024.0).collect();
    Volume::new("pattern", "pattern", dims, [0.7, 1.25, 2.5], VoxelData::F32(data)).unwrap()
}

/// Writes the pattern as a series whose file names do not follow the slices: slice z goes to
/// `img_{(z · 5) mod 9}.dcm`, so name order is 0, 2, 4, 6, 8, 1, 3, 5, 7 in z.
fn shuffled_series(name: &str) -> (PathBuf, Vec<PathBuf>) {
    let dir = scratch_dir(name);
    let written = io::save_dicom_series(&pattern(), &dir.join("tmp"), -1024.0).unwrap();
    let files = written
        .iter()
        .enumerate()
        .map(|(z, p)| {
            let to = dir.join(format!("img_{}.dcm", (z * 5) % 9));
            std::fs::rename(p, &to).unwrap();
            to
        })
        .collect();
    std::fs::remove_dir(dir.join("tmp")).unwrap();
    // Not DICOM: skipped, as a folder of exported files often holds such.
    std::fs::write(dir.join("README.txt"), "not an image").unwrap();
    (dir, files)
}

#[test]
fn a_generated_series_is_sorted_by_position_not_by_name() {
    let (dir, _) = shuffled_series("dicom-sorted");
    let v = load(&dir).unwrap();
    let want = pattern();
    assert_eq!(v.dims, want.dims);
    for a in 0..3 {
        assert!(near(v.spacing[a], want.spacing[a]), "axis {a}: {:?}", v.spacing);
    }
    assert!(voxels(&v) == voxels(&want), "the voxels, slice for slice");
    assert!(v.window.is_none(), "no window written");
    assert!(matches!(TransferFunction::for_volume("window", &v), Err(render_backend::tf::TfError::NoWindow(_))));
}

#[test]
fn a_missing_slice_is_reported_between_the_two_files_around_it() {
    let (dir, files) = shuffled_series("dicom-gap");
    // Slice 4 (img_2.dcm) goes: slices 3 (img_6) and 5 (img_7) are then 5 mm apart.
    std::fs::remove_file(&files[4]).unwrap();
    let e = load(&dir).unwrap_err();
    assert!(matches!(e, VolumeError::Geometry { .. }), "{e}");
    let m = e.to_string();
    assert!(m.contains("1 slice(s) missing between img_6.dcm and img_7.dcm"), "{m}");
    assert!(m.contains("5.000 mm apart") && m.contains("2.500 mm"), "{m}");
}

#[test]
fn uneven_spacing_is_refused_with_the_files_named() {
    let (dir, files) = shuffled_series("dicom-uneven");
    // Slice 6 (img_3) moves 0.4 mm towards slice 5 (img_7).
    set(&files[6], tags::IMAGE_POSITION_PATIENT, strs(&["-7", "-7.5", "14.6"]));
    let m = load(&dir).unwrap_err().to_string();
    assert!(m.contains("uneven spacing: img_7.dcm and img_3.dcm are 2.100 mm apart"), "{m}");
}

#[test]
fn a_series_that_mixes_sizes_or_orientations_is_refused_naming_the_first_bad_file() {
    let (dir, files) = shuffled_series("dicom-mixed");
    // A 4 × 4 image among 20 × 12 ones.
    let small = Volume::new("s", "s", [4, 4, 1], [1.0; 3], VoxelData::F32(vec![0.0; 16])).unwrap();
    let other = io::save_dicom_series(&small, &scratch_dir("dicom-mixed-small"), -1024.0).unwrap();
    std::fs::copy(&other[0], dir.join("img_5b.dcm")).unwrap();
    let e = load(&dir).unwrap_err();
    assert!(matches!(&e, VolumeError::MixedSeries { path, .. } if path.ends_with("img_5b.dcm")), "{e}");
    assert!(e.to_string().contains("4×4 pixels where img_0.dcm has 20×12"), "{e}");
    std::fs::remove_file(dir.join("img_5b.dcm")).unwrap();
    // A sagittal slice among axial ones; img_3 sorts before img_8, which is also changed.
    for f in [&files[6], &files[8]] {
        set(f, tags::IMAGE_ORIENTATION_PATIENT, strs(&["0", "1", "0", "0", "0", "-1"]));
    }
    let e = load(&dir).unwrap_err();
    assert!(matches!(&e, VolumeError::MixedSeries { path, .. } if path.ends_with("img_3.dcm")), "{e}");
    assert!(e.to_string().contains("Image Orientation (Patient)"), "{e}");
}

#[test]
fn bad_folders_and_files_get_errors_that_name_them() {
    let empty = scratch_dir("dicom-empty");
    std::fs::write(empty.join("notes.txt"), "x").unwrap();
    let m = load(&empty).unwrap_err().to_string();
    assert!(m.contains("no DICOM files"), "{m}");
    // A truncated file: the header parses no further than its cut.
    let (dir, files) = shuffled_series("dicom-truncated");
    let bytes = std::fs::read(&files[0]).unwrap();
    std::fs::write(&files[0], &bytes[..bytes.len() / 2]).unwrap();
    let m = load(&dir).unwrap_err().to_string();
    assert!(m.contains("img_0.dcm"), "{m}");
    // An element claiming far more bytes than the file holds is refused before the parser
    // allocates it (the parser sizes a value by its declared length: found by fuzzing, where
    // an 800-byte file cost 1.2 GB).
    let (dir, files) = shuffled_series("dicom-long");
    let mut bytes = std::fs::read(&files[2]).unwrap();
    let at = bytes.windows(8).position(|w| w == [0xE0, 0x7F, 0x10, 0x00, b'O', b'W', 0, 0]).expect("Pixel Data");
    bytes[at + 8..at + 12].copy_from_slice(&0x4000_0000u32.to_le_bytes());
    std::fs::write(&files[2], &bytes).unwrap();
    let m = load(&dir).unwrap_err().to_string();
    assert!(m.contains("img_1.dcm") && m.contains("claims 1073741824 bytes"), "{m}");
    // The files' bytes are bounded before any is read whole.
    let (dir, _) = shuffled_series("dicom-capped");
    let e = io::load_file(&dir, &LoadOptions { max_bytes: 1000, confine: None }).unwrap_err();
    assert!(matches!(e, VolumeError::TooLarge { .. }), "{e}");
}

/// A generated series renders: it is a volume like any other.
#[test]
fn a_dicom_series_renders() {
    let (dir, _) = shuffled_series("dicom-render");
    let v = std::sync::Arc::new(load(&dir).unwrap());
    let tf = TransferFunction::from_spec("window:0.2:0.6").unwrap();
    let r = render_backend::Renderer::new(v.clone(), &tf, Default::default(), render_backend::BackendKind::Reference)
        .unwrap();
    let cam = reprojection::Camera::orbit(
        v.bounding_radius(),
        30.0,
        20.0,
        0.0,
        1.2,
        40.0,
        reprojection::Viewport::new(64, 64),
    );
    use reprojection::FrameSource;
    let f = r.render_frame(&cam, reprojection::DepthHeuristic::RelativeThreshold, Default::default()).unwrap();
    let covered = f.color.chunks_exact(4).filter(|p| p[3] > 0).count();
    assert!(covered > 64 * 64 / 10, "{covered} pixels covered");
}

fn strs(v: &[&str]) -> PrimitiveValue {
    PrimitiveValue::Strs(v.iter().map(|s| s.to_string()).collect())
}

/// Rewrites one element of a DICOM file.
fn set(path: &Path, tag: dicom_core::Tag, value: PrimitiveValue) {
    let mut obj = dicom_object::open_file(path).unwrap();
    obj.put(DataElement::new(tag, VR::DS, value));
    obj.write_to_file(path).unwrap();
}

/// Four steps of the pattern, step k shifted by 100·k HU: one series over time.
fn time_steps() -> Vec<Volume> {
    let p = pattern();
    let VoxelData::F32(d) = &p.data else { unreachable!() };
    (0..4)
        .map(|k| {
            let data = d.iter().map(|v| v + 100.0 * k as f32).collect();
            Volume::new("t", format!("step{k}"), p.dims, p.spacing, VoxelData::F32(data)).unwrap()
        })
        .collect()
}

/// A series whose slices repeat their positions, told apart by Temporal Position Identifier:
/// file names sort by position (slice_0001_t0, slice_0001_t1, …), so only the tag orders time.
/// Each step reads back exactly; the plain loader gives step 0.
#[test]
fn a_dicom_series_over_time_opens_step_by_step() {
    let dir = scratch_dir("dicom-time");
    let want = time_steps();
    io::save_dicom_time_series(&want, &dir, -1024.0).unwrap();
    let s = io::TimeSeries::open(&dir, &LoadOptions::default()).unwrap().expect("a series over time");
    assert_eq!((s.steps, s.dims), (4, [20, 12, 9]));
    for a in 0..3 {
        assert!(near(s.spacing[a], want[0].spacing[a]), "axis {a}: {:?}", s.spacing);
    }
    for k in [3, 0, 2, 1] {
        let v = s.load_step(k).unwrap();
        assert!(voxels(&v) == voxels(&want[k]), "step {k}");
    }
    assert!(voxels(&load(&dir).unwrap()) == voxels(&want[0]), "a plain load is step 0");
    // One volume is no series.
    let (single, _) = shuffled_series("dicom-time-single");
    assert!(io::TimeSeries::open(&single, &LoadOptions::default()).unwrap().is_none());
}

/// A step missing a slice is refused with its file named; repeated positions without a time
/// tag are refused with the tags named.
#[test]
fn a_dicom_series_over_time_with_a_step_short_or_no_time_tag_is_refused() {
    let dir = scratch_dir("dicom-time-short");
    io::save_dicom_time_series(&time_steps(), &dir, -1024.0).unwrap();
    std::fs::remove_file(dir.join("slice_0005_t2.dcm")).unwrap();
    let e = io::TimeSeries::open(&dir, &LoadOptions::default()).unwrap_err().to_string();
    assert!(e.contains("time step 3") && e.contains("8 slices at 8 positions where the series has 9"), "{e}");
    assert!(e.contains("_t2.dcm"), "{e}");

    let (dir, files) = shuffled_series("dicom-time-untagged");
    std::fs::copy(&files[3], dir.join("copy.dcm")).unwrap();
    let e = load(&dir).unwrap_err().to_string();
    assert!(e.contains("repeat positions") && e.contains("Temporal Position Identifier"), "{e}");
}
