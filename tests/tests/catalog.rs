//! The server's scene catalog on real files: what a client may make it open (issue 17, finding
//! 3), and how much it keeps (finding 4).

use render_backend::catalog::VolumeCatalog;
use render_backend::cpu::CpuConfig;
use render_backend::io::{self, NrrdEncoding};
use render_backend::{BackendKind, RenderSettings};
use reprojection::Catalog;
use std::path::Path;
use voxwarp_tests::scratch_dir;

fn catalog(data: &Path) -> VolumeCatalog {
    VolumeCatalog::new(
        vec!["builtin:sphere:16".into()],
        Some(data.to_path_buf()),
        "iso".into(),
        RenderSettings::default(),
        BackendKind::Cpu(CpuConfig::default()),
    )
}

fn refusal(c: &VolumeCatalog, scene: &str) -> String {
    match c.open(scene, "iso") {
        Ok(_) => panic!("{scene} was opened"),
        Err(e) => e,
    }
}

/// A detached NRRD header in `dir` whose `data file:` line says `target`.
fn nhdr_pointing_at(dir: &Path, name: &str, target: &str) {
    let v = render_backend::builtin::from_spec("sphere:16").unwrap();
    let p = dir.join(format!("{name}.nhdr"));
    io::save_nrrd(&v, &p, NrrdEncoding::Raw).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    let text: String = text
        .lines()
        .map(|l| if l.starts_with("data file:") { format!("data file: {target}") } else { l.into() })
        .map(|l| l + "\n")
        .collect();
    std::fs::write(&p, text).unwrap();
}

#[test]
fn every_file_a_client_makes_the_server_open_stays_inside_the_data_folder() {
    let base = scratch_dir("catalog-confine");
    let data = base.join("data");
    std::fs::create_dir_all(&data).unwrap();
    let v = render_backend::builtin::from_spec("sphere:16").unwrap();
    // Outside the folder: a volume's bytes (standing in for /etc/passwd) and a sidecar.
    io::save_raw(&v, &base.join("secret.raw")).unwrap();
    nhdr_pointing_at(&data, "ok", "ok.raw");
    io::save_raw(&v, &data.join("ok.raw")).unwrap();
    nhdr_pointing_at(&data, "absolute", base.join("secret.raw").to_str().unwrap());
    nhdr_pointing_at(&data, "dotdot", "../secret.raw");
    // A link inside that leads out, as a detached data file ...
    std::os::unix::fs::symlink(base.join("secret.raw"), data.join("link-data.raw")).unwrap();
    nhdr_pointing_at(&data, "via-link", "link-data.raw");
    // ... as a raw file's sidecar ...
    std::fs::copy(base.join("secret.raw"), data.join("sidecar.raw")).unwrap();
    std::os::unix::fs::symlink(base.join("secret.json"), data.join("sidecar.json")).unwrap();
    // ... and as the file named.
    std::os::unix::fs::symlink(base.join("secret.raw"), data.join("named.raw")).unwrap();

    let c = catalog(&data);
    assert!(c.open("ok.nhdr", "iso").is_ok(), "the header and data inside load");
    for (scene, names) in [
        ("absolute.nhdr", "secret.raw"),
        ("dotdot.nhdr", "secret.raw"),
        ("via-link.nhdr", "link-data.raw"),
        ("sidecar.raw", "sidecar.json"),
    ] {
        let e = refusal(&c, scene);
        assert!(e.contains("outside the data folder") && e.contains(names), "{scene}: {e}");
    }
    assert!(refusal(&c, "named.raw").contains("leaves the data folder"), "{}", refusal(&c, "named.raw"));
    // What the operator names on the command line is not confined.
    assert!(io::load(data.join("absolute.nhdr").to_str().unwrap(), &Default::default()).is_ok());
}

#[test]
fn the_scene_cache_keys_by_canonical_path_and_keeps_to_its_budget() {
    let data = scratch_dir("catalog-cache");
    let v = render_backend::builtin::from_spec("sphere:16").unwrap();
    io::save_raw(&v, &data.join("v.raw")).unwrap();
    io::save_raw(&v, &data.join("w.raw")).unwrap();
    let bytes = v.voxel_bytes() as u64;
    let mut c = catalog(&data);
    c.cache_bytes = bytes * 3 / 2;
    for alias in ["v.raw", "./v.raw", "././v.raw", "sub/../v.raw"] {
        let _ = c.open(alias, "iso");
    }
    let s = c.cache_stats();
    assert_eq!((s.entries, s.bytes), (1, bytes), "aliases of one file are one entry");
    c.open("w.raw", "iso").unwrap();
    assert_eq!(c.cache_stats().entries, 1, "over budget: the least recently used went");
    c.open("v.raw", "iso").unwrap();
    c.cache_bytes = bytes * 5 / 2;
    c.open("w.raw", "iso").unwrap();
    c.open("v.raw", "iso").unwrap();
    assert_eq!(c.cache_stats(), render_backend::catalog::CacheStats { entries: 2, bytes: 2 * bytes });
}

/// Finding 10: the cpu backend's message names the limit it applies, and `serve`'s default load
/// cap (`--max-volume-mb`, MAX_VOXEL_BYTES in MiB) is under it.
#[test]
fn the_cpu_limit_its_message_and_the_server_default_agree() {
    use render_backend::cpu::{CpuRenderer, MAX_VOXEL_BYTES};
    use render_backend::{TransferFunction, Volume, VoxelData};
    let tiny = Volume::new("t", "tiny", [1, 1, 2], [1.0; 3], VoxelData::U8(vec![0, 1])).unwrap();
    let tf = TransferFunction::from_spec("iso").unwrap();
    let e = CpuRenderer::new(std::sync::Arc::new(tiny), &tf, RenderSettings::default(), CpuConfig::default())
        .err()
        .expect("2 bytes are refused")
        .to_string();
    assert!(e.contains(&MAX_VOXEL_BYTES.to_string()) && e.contains("1 GiB"), "{e}");
    assert!(MAX_VOXEL_BYTES < 1 << 30 && (MAX_VOXEL_BYTES >> 20) << 20 <= MAX_VOXEL_BYTES);
    // A 1 GiB header is refused by the loader under that cap, before anything is read.
    let data = scratch_dir("catalog-cap");
    std::fs::write(
        data.join("big.nhdr"),
        "NRRD0004\ntype: uint8\ndimension: 3\nsizes: 1024 1024 1024\nencoding: raw\ndata file: big.raw\n\n",
    )
    .unwrap();
    let opts = io::LoadOptions { max_bytes: ((MAX_VOXEL_BYTES >> 20) << 20) as u64, confine: None };
    let e = io::load(data.join("big.nhdr").to_str().unwrap(), &opts).unwrap_err().to_string();
    assert!(e.contains("1073741824 bytes, over the memory cap of 1072693248"), "{e}");
}

/// Finding 8: the server's own `--tf FILE` is read once and used; a client sends inline control
/// points, validated and capped; a client never names a file.
#[test]
fn transfer_functions_come_from_the_servers_file_inline_points_or_presets() {
    let bone = concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/tf/bone.json");
    let data = scratch_dir("catalog-tf");
    let mut c = catalog(&data);
    c.default_tf = bone.into();
    let file = render_backend::TransferFunction::load(Path::new(bone)).unwrap();
    assert_eq!(c.transfer_function(bone).unwrap().points, file.points, "the server's own file");
    assert!(c.open("builtin:sphere:16", bone).is_ok());
    let inline = c.transfer_function(&file.to_json()).unwrap();
    assert_eq!((inline.name.as_str(), inline.points), ("inline", file.points.clone()));
    assert!(c.transfer_function("iso:0.3").is_ok());
    let refused = |spec: &str| c.transfer_function(spec).unwrap_err();
    assert!(refused("/etc/other.json").contains("not files"));
    let many = format!("{{\"points\": [{}]}}", vec!["[0.5, 1, 1, 1, 0.5]"; 300].join(","));
    assert!(refused(&many).contains("300 control points, more than the 256 allowed"), "{}", refused(&many));
    let long = format!("{{\"points\": [[0.5, 1, 1, 1, 0.5]], \"pad\": \"{}\"}}", "x".repeat(20_000));
    assert!(refused(&long).contains("over the 16384 allowed"), "{}", refused(&long));
    assert!(refused("{\"points\": [[0.5, 2, 1, 1, 0.5]]}").contains("in [0, 1]"));
    assert!(refused("{\"points\": []}").contains("at least one control point"));
    assert!(refused("{\"points\": [[0.5, 1, 1]]}").contains("inline"));
    assert!(refused("{\"points\": [[0.5, 1, 1, 1, 0.5]], \"evil\": 1}").contains("unknown field"));
}
