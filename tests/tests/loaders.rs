//! Every loader round-trips what its writer wrote, and every kind of bad input gets its own error.

use proptest::prelude::*;
use render_backend::io::{self, LoadOptions, NrrdEncoding};
use render_backend::{Volume, VolumeError, VoxelData};
use std::io::Write;
use std::path::Path;
use voxwarp_tests::{brainsmall, scratch_dir};

fn opts() -> LoadOptions {
    LoadOptions::default()
}

fn sample_volumes() -> Vec<Volume> {
    let dims = [5, 4, 3];
    let n = 60;
    vec![
        Volume::new("t", "u8", dims, [1.0, 1.5, 2.0], VoxelData::U8((0..n).map(|i| (i * 7 % 256) as u8).collect()))
            .unwrap(),
        Volume::new(
            "t",
            "u16",
            dims,
            [0.5, 0.5, 1.25],
            VoxelData::U16((0..n).map(|i| (i * 1009 % 65536) as u16).collect()),
        )
        .unwrap(),
        Volume::new(
            "t",
            "f32",
            dims,
            [1.0; 3],
            VoxelData::F32((0..n).map(|i| (i as f32 * 0.37).sin() * 100.0).collect()),
        )
        .unwrap(),
    ]
}

fn assert_same(a: &Volume, b: &Volume, what: &str) {
    assert_eq!(a.dims, b.dims, "{what}: dims");
    assert_eq!(a.data, b.data, "{what}: data");
    for k in 0..3 {
        assert!((a.spacing[k] - b.spacing[k]).abs() < 1e-6, "{what}: spacing {:?} vs {:?}", a.spacing, b.spacing);
    }
}

#[test]
fn every_format_round_trips_every_dtype_it_holds() {
    let dir = scratch_dir("roundtrip");
    for v in sample_volumes() {
        let t = v.data.dtype();
        let cases: Vec<(String, Box<dyn Fn(&Path) -> Result<(), VolumeError>>)> = vec![
            (format!("{t}.raw"), Box::new(|p| io::save_raw(&v, p))),
            (format!("{t}.nrrd"), Box::new(|p| io::save_nrrd(&v, p, NrrdEncoding::Raw))),
            (format!("{t}-gz.nrrd"), Box::new(|p| io::save_nrrd(&v, p, NrrdEncoding::Gzip))),
            (format!("{t}.nhdr"), Box::new(|p| io::save_nrrd(&v, p, NrrdEncoding::Raw))),
            (format!("{t}-gz.nhdr"), Box::new(|p| io::save_nrrd(&v, p, NrrdEncoding::Gzip))),
            (format!("{t}.nii"), Box::new(|p| io::save_nifti(&v, p))),
            (format!("{t}.nii.gz"), Box::new(|p| io::save_nifti(&v, p))),
        ];
        for (name, save) in cases {
            let p = dir.join(&name);
            save(&p).unwrap();
            let back = io::load(p.to_str().unwrap(), &opts()).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_same(&v, &back, &name);
        }
    }
    let u8_vol = &sample_volumes()[0];
    let p = dir.join("a.den");
    io::save_den(u8_vol, &p).unwrap();
    let back = io::load(p.to_str().unwrap(), &opts()).unwrap();
    assert_eq!((back.dims, &back.data), (u8_vol.dims, &u8_vol.data));
    assert!(matches!(io::save_den(&sample_volumes()[1], &dir.join("b.den")), Err(VolumeError::Unsupported { .. })));
}

fn write_raw(dir: &Path, name: &str, sidecar: &str, bytes: &[u8]) -> String {
    std::fs::write(dir.join(format!("{name}.json")), sidecar).unwrap();
    let p = dir.join(format!("{name}.raw"));
    std::fs::write(&p, bytes).unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn bad_raw_input_gets_its_own_error() {
    let dir = scratch_dir("bad-raw");
    let side =
        |dims: &str, dtype: &str| format!(r#"{{"dims":{dims},"dtype":"{dtype}","spacing":[1,1,1],"endian":"little"}}"#);
    let e = io::load(&write_raw(&dir, "short", &side("[4,4,4]", "u8"), &[0; 63]), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::Truncated { expected: 64, found: 63, .. }), "{e}");
    assert!(e.to_string().contains("short.raw"), "error names the file: {e}");
    let e = io::load(&write_raw(&dir, "long", &side("[4,4,4]", "u16"), &[0; 130]), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::SizeMismatch { expected: 128, found: 130, .. }), "{e}");
    let huge = "[4294967296,4294967296,4294967296]";
    let e = io::load(&write_raw(&dir, "overflow", &side(huge, "u8"), &[0; 8]), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::DimsOverflow { .. }), "{e}");
    // 1 GiB of dims against a 1 MiB cap: refused before anything is allocated or read.
    let capped = LoadOptions { max_bytes: 1 << 20, confine: None };
    let e = io::load(&write_raw(&dir, "big", &side("[1024,1024,1024]", "u8"), &[0; 8]), &capped).unwrap_err();
    assert!(matches!(e, VolumeError::TooLarge { bytes: 1073741824, cap: 1048576, .. }), "{e}");
    let e = io::load(&write_raw(&dir, "i64", &side("[2,2,2]", "i64"), &[0; 64]), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::UnknownDtype { ref dtype, .. } if dtype == "i64"), "{e}");
    let mut nan = vec![0u8; 32];
    nan[12..16].copy_from_slice(&f32::NAN.to_le_bytes());
    let e = io::load(&write_raw(&dir, "nan", &side("[2,2,2]", "f32"), &nan), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::NonFinite { index: 3, .. }), "{e}");
    let mut inf = vec![0u8; 32];
    inf[28..32].copy_from_slice(&f32::INFINITY.to_le_bytes());
    let e = io::load(&write_raw(&dir, "inf", &side("[2,2,2]", "f32"), &inf), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::NonFinite { index: 7, .. }), "{e}");
    let e = io::load(&write_raw(&dir, "junk", "{not json", &[0; 8]), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::Header { .. }) && e.to_string().contains("junk.json"), "{e}");
    let e = io::load(dir.join("absent.raw").to_str().unwrap(), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::Io { .. }) && e.to_string().contains("absent.json"), "{e}");
    assert!(matches!(io::load("volume.xyz", &opts()), Err(VolumeError::UnknownSource(_))));
    assert!(matches!(io::load("builtin:teapot", &opts()), Err(VolumeError::UnknownBuiltin(_))));
    assert!(matches!(io::load("builtin:sphere:1", &opts()), Err(VolumeError::UnknownBuiltin(_))));
}

#[test]
fn bad_compressed_and_header_input_gets_its_own_error() {
    let dir = scratch_dir("bad-gz");
    let v = &sample_volumes()[1];
    // Corrupt gzip: a valid NRRD header followed by bytes that are not a gzip stream.
    let p = dir.join("corrupt.nrrd");
    std::fs::write(&p, b"NRRD0004\ntype: uint16\ndimension: 3\nsizes: 5 4 3\nencoding: gzip\n\nthis is not gzip")
        .unwrap();
    let e = io::load(p.to_str().unwrap(), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::Gzip { .. }), "{e}");
    // A valid gzip stream that holds too few bytes.
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    gz.write_all(&[0u8; 100]).unwrap();
    let mut bytes = b"NRRD0004\ntype: uint16\ndimension: 3\nsizes: 5 4 3\nencoding: gzip\n\n".to_vec();
    bytes.extend(gz.finish().unwrap());
    let p = dir.join("short-gz.nrrd");
    std::fs::write(&p, bytes).unwrap();
    let e = io::load(p.to_str().unwrap(), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::Truncated { expected: 120, found: 100, .. }), "{e}");
    // A gzip bomb's worth of dims is refused by the cap, not decompressed.
    let p = dir.join("bomb.nrrd");
    std::fs::write(&p, b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 4096 4096 4096\nencoding: gzip\n\n").unwrap();
    let e = io::load(p.to_str().unwrap(), &LoadOptions { max_bytes: 1 << 24, confine: None }).unwrap_err();
    assert!(matches!(e, VolumeError::TooLarge { .. }), "{e}");
    // NIfTI: corrupt .nii.gz, a truncated .nii, an unsupported datatype.
    let p = dir.join("corrupt.nii.gz");
    std::fs::write(&p, b"\x1f\x8b\x08\x00garbage garbage garbage").unwrap();
    assert!(matches!(io::load(p.to_str().unwrap(), &opts()), Err(VolumeError::Gzip { .. })));
    let p = dir.join("ok.nii");
    io::save_nifti(v, &p).unwrap();
    let full = std::fs::read(&p).unwrap();
    std::fs::write(&p, &full[..full.len() - 10]).unwrap();
    assert!(matches!(io::load(p.to_str().unwrap(), &opts()), Err(VolumeError::Truncated { .. })));
    let mut i16_type = full.clone();
    i16_type[70..72].copy_from_slice(&4i16.to_le_bytes());
    std::fs::write(&p, &i16_type).unwrap();
    let e = io::load(p.to_str().unwrap(), &opts()).unwrap_err();
    assert!(matches!(e, VolumeError::UnknownDtype { .. }) && e.to_string().contains("int16"), "{e}");
    std::fs::write(&p, &full[..100]).unwrap();
    assert!(matches!(io::load(p.to_str().unwrap(), &opts()), Err(VolumeError::Header { .. })));
    // NRRD: unknown type, missing magic, 5D, a dimension that the sizes contradict (4D over
    // time is a series: tests/tests/series.rs).
    for (name, text) in [
        ("type.nrrd", "NRRD0004\ntype: double\ndimension: 3\nsizes: 1 1 1\n\n"),
        ("magic.nrrd", "NRRX\ntype: uint8\n\n"),
        ("5d.nrrd", "NRRD0004\ntype: uint8\ndimension: 5\nsizes: 1 1 1 1 1\n\n"),
        ("4d-3.nrrd", "NRRD0004\ntype: uint8\ndimension: 4\nsizes: 1 1 1\n\n"),
        ("3d-4.nrrd", "NRRD0004\ntype: uint8\ndimension: 3\nsizes: 1 1 1 2\n\n"),
        ("4d-0.nrrd", "NRRD0004\ntype: uint8\ndimension: 4\nsizes: 1 1 1 0\n\n"),
    ] {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        let e = io::load(p.to_str().unwrap(), &opts()).unwrap_err();
        assert!(
            matches!(
                e,
                VolumeError::UnknownDtype { .. } | VolumeError::Header { .. } | VolumeError::Unsupported { .. }
            ),
            "{name}: {e}"
        );
        assert!(e.to_string().contains(name), "{e}");
    }
    // .den: wrong version short, and a truncated body.
    let p = dir.join("bad.den");
    std::fs::write(&p, [7u8; 80]).unwrap();
    assert!(matches!(io::load(p.to_str().unwrap(), &opts()), Err(VolumeError::Header { .. })));
    io::save_den(&sample_volumes()[0], &p).unwrap();
    let full = std::fs::read(&p).unwrap();
    std::fs::write(&p, &full[..full.len() - 1]).unwrap();
    assert!(matches!(
        io::load(p.to_str().unwrap(), &opts()),
        Err(VolumeError::Truncated { expected: 60, found: 59, .. })
    ));
}

#[test]
fn brainsmall_loads_as_the_volpack_mri() {
    let Some(path) = brainsmall() else { return };
    let v = io::load("brainsmall", &opts()).unwrap();
    assert_eq!(v.dims, [128, 128, 84]);
    assert_eq!(v.data.dtype(), "u8");
    assert_eq!(v.voxel_bytes() as u64 + 62, std::fs::metadata(path).unwrap().len());
    // An MRI of a head: mostly dark air, a bright skull and brain.
    let VoxelData::U8(d) = &v.data else { unreachable!() };
    let dark = d.iter().filter(|&&x| x < 30).count() as f64 / d.len() as f64;
    let max = *d.iter().max().unwrap();
    assert!(dark > 0.3 && max > 150, "dark fraction {dark}, max {max}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]
    #[test]
    fn random_u16_volumes_round_trip_through_gzip_formats(
        dims in (1usize..7, 1usize..7, 1usize..7),
        seed in any::<u64>(),
    ) {
        let n = dims.0 * dims.1 * dims.2;
        let data: Vec<u16> = (0..n as u64).map(|i| (seed.wrapping_mul(i + 1) >> 17) as u16).collect();
        let v = Volume::new("t", "p", [dims.0, dims.1, dims.2], [1.0; 3], VoxelData::U16(data)).unwrap();
        let dir = scratch_dir(&format!("prop-{seed}"));
        for name in ["p.nii.gz", "p.nrrd"] {
            let p = dir.join(name);
            if name.ends_with("gz") { io::save_nifti(&v, &p).unwrap() } else { io::save_nrrd(&v, &p, NrrdEncoding::Gzip).unwrap() }
            let back = io::load(p.to_str().unwrap(), &opts()).unwrap();
            prop_assert_eq!(&back.data, &v.data);
            prop_assert_eq!(back.dims, v.dims);
        }
        std::fs::remove_dir_all(dir).unwrap();
    }
}
