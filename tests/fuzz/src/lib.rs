//! The bodies of the fuzz targets: each takes any bytes and must return, never panic, hang or
//! allocate without bound. `cargo fuzz run TARGET --fuzz-dir tests/fuzz` runs one; the replay
//! test below runs every committed corpus file through its target on stable, in CI. CI compiles
//! this file inside the main workspace (`tests/tests/fuzz_replay.rs` includes it), so the
//! replay shares the workspace's build instead of building every dependency again.

pub mod viewer;

use net::wire::{self, Kind};
use std::io::Write;
use std::path::PathBuf;

/// `tests/fuzz`, from whichever crate compiles this file: the fuzz crate itself (whose manifest
/// is there) or the workspace's `tests` crate (one folder up).
pub fn fuzz_dir() -> PathBuf {
    let here = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    if here.join("corpus").is_dir() {
        here.to_path_buf()
    } else {
        here.join("fuzz")
    }
}

/// A framed message, then its header as the struct its kind names; frame pairs are decoded
/// whole, as the client does.
pub fn wire(data: &[u8]) {
    let rt = tokio::runtime::Builder::new_current_thread().build().expect("a runtime");
    let mut r = data;
    while let Ok(m) = rt.block_on(wire::read_message(&mut r)) {
        let _ = match m.kind {
            Kind::Hello => m.decode::<wire::Hello>().map(drop),
            Kind::Welcome => m.decode::<wire::Welcome>().map(drop),
            Kind::SelectScene => m.decode::<wire::SelectScene>().map(drop),
            Kind::SetTransferFunction => m.decode::<wire::SetTransferFunction>().map(drop),
            Kind::RenderRequest => m.decode::<wire::RenderRequest>().map(drop),
            Kind::FramePair => {
                let _ = net::client::decode_pair(&m);
                Ok(())
            }
            Kind::Error => m.decode::<wire::ErrorMsg>().map(drop),
            Kind::Bye | Kind::Status => Ok(()),
            Kind::StatusReply => m.decode::<wire::ServerStatus>().map(drop),
            Kind::Assign => m.decode::<wire::AssignRequest>().map(drop),
            Kind::Queued => m.decode::<wire::Queued>().map(drop),
            Kind::Assigned => m.decode::<wire::Assigned>().map(drop),
            Kind::Lost => m.decode::<wire::Lost>().map(drop),
            Kind::Ack => m.decode::<wire::Ack>().map(drop),
        };
    }
}

/// Each codec's decoder on a small frame whose size and codec the first bytes choose.
pub fn codecs(data: &[u8]) {
    use net::codec;
    use net::wire::{ColorCodec, DepthCodec};
    use reprojection::DepthPrecision;
    let [a, b, c, rest @ ..] = data else { return };
    let (w, h) = (1 + (*a as u32 % 64), 1 + (*b as u32 % 64));
    let color = [ColorCodec::Raw, ColorCodec::Snappy, ColorCodec::Jpeg(85), ColorCodec::Jpeg(85)][(*c & 3) as usize];
    let depth = [DepthCodec::Raw, DepthCodec::Snappy, DepthCodec::PredictSnappy][((*c >> 1) % 3) as usize];
    let precision = if *c & 8 == 0 { DepthPrecision::Bits8 } else { DepthPrecision::Bits16 };
    let _ = codec::decode_color(rest, w, h, color);
    let _ = codec::decode_depth(rest, w, h, precision, depth);
    let _ = codec::decode_normals(rest, w, h);
}

/// A private scratch folder per process (fuzzers run several).
fn scratch() -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("a scratch folder");
    d
}

fn write(name: &str, data: &[u8]) -> PathBuf {
    let p = scratch().join(name);
    std::fs::File::create(&p).and_then(|mut f| f.write_all(data)).expect("a scratch file");
    p
}

/// Loads cap voxel payloads at 1 MiB, so a header can claim anything without costing memory.
fn load(p: &std::path::Path) {
    let opts = render_backend::io::LoadOptions { max_bytes: 1 << 20, confine: Some(scratch()) };
    let _ = render_backend::io::load_file(p, &opts);
}

/// The raw loader's JSON sidecar, beside 4 KiB of voxels.
pub fn raw_sidecar(data: &[u8]) {
    write("v.raw", &[7u8; 4096]);
    write("v.json", data);
    load(&scratch().join("v.raw"));
}

/// A NRRD: attached when the bytes say so, or detached onto a 4 KiB data file beside it.
pub fn nrrd(data: &[u8]) {
    write("d.raw", &[7u8; 4096]);
    load(&write("v.nhdr", data));
    load(&write("v.nrrd", data));
}

/// NIfTI-1, plain and (for bytes that are gzip) compressed.
pub fn nifti(data: &[u8]) {
    load(&write("v.nii", data));
    if data.starts_with(&[0x1f, 0x8b]) {
        load(&write("v.nii.gz", data));
    }
}

/// One DICOM file, and the same file as a one-file series folder.
pub fn dicom(data: &[u8]) {
    let p = write("v.dcm", data);
    load(&p);
    let dir = scratch().join("series");
    std::fs::create_dir_all(&dir).expect("a scratch folder");
    std::fs::copy(&p, dir.join("a.dcm")).expect("a scratch file");
    load(&dir);
}

pub fn den(data: &[u8]) {
    load(&write("v.den", data));
}

pub fn tf_json(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(tf) = render_backend::TransferFunction::from_json("fuzz", text) {
            // What a parsed function is used for: evaluation and the round trip clients send.
            let _ = tf.eval(0.5);
            let back = render_backend::TransferFunction::from_json("fuzz", &tf.to_json()).expect("round trip");
            assert_eq!(back.points, tf.points);
        }
    }
}

pub fn dtrack(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        for line in text.lines() {
            let _ = viewer::tracker::parse_6d(line);
        }
        let _ = viewer::tracker::body_in_datagram(text, 0);
    }
}

pub fn wall_toml(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = viewer::wall_file::parse(text, "fuzz");
    }
}

#[cfg(test)]
mod replay {
    /// Every committed corpus and crash file, through its target.
    #[test]
    fn every_corpus_file_replays_cleanly() {
        let root = super::fuzz_dir().join("corpus");
        let targets: [(&str, fn(&[u8])); 10] = [
            ("wire", super::wire),
            ("codecs", super::codecs),
            ("raw_sidecar", super::raw_sidecar),
            ("nrrd", super::nrrd),
            ("nifti", super::nifti),
            ("den", super::den),
            ("dicom", super::dicom),
            ("tf_json", super::tf_json),
            ("dtrack", super::dtrack),
            ("wall_toml", super::wall_toml),
        ];
        for (name, f) in targets {
            let dir = root.join(name);
            let files: Vec<_> = std::fs::read_dir(&dir)
                .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
                .map(|e| e.unwrap().path())
                .collect();
            assert!(!files.is_empty(), "{name}: an empty corpus");
            for p in &files {
                f(&std::fs::read(p).unwrap());
            }
            eprintln!("{name}: {} files replayed", files.len());
        }
    }
}

#[cfg(test)]
mod seeds {

    fn put(target: &str, name: &str, bytes: &[u8]) {
        let d = super::fuzz_dir().join("corpus").join(target);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(name), bytes).unwrap();
    }

    /// Writes the seed corpora from real files and messages: `cargo test -- --ignored seeds`.
    #[test]
    #[ignore]
    fn write_seed_corpora() {
        use render_backend::io::{self, NrrdEncoding};
        let assets = super::fuzz_dir().join("../../assets");
        let v = render_backend::builtin::from_spec("sphere:8").unwrap();
        let tmp = std::env::temp_dir().join("voxwarp-fuzz-seeds");
        std::fs::create_dir_all(&tmp).unwrap();
        let file = |n: &str| std::fs::read(tmp.join(n)).unwrap();
        io::save_raw(&v, &tmp.join("s.raw")).unwrap();
        put("raw_sidecar", "sphere.json", &file("s.json"));
        io::save_nrrd(&v, &tmp.join("s.nrrd"), NrrdEncoding::Raw).unwrap();
        put("nrrd", "attached.nrrd", &file("s.nrrd"));
        io::save_nrrd(&v, &tmp.join("g.nrrd"), NrrdEncoding::Gzip).unwrap();
        put("nrrd", "gzip.nrrd", &file("g.nrrd"));
        put(
            "nrrd",
            "detached.nhdr",
            b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 16 16 16\nencoding: raw\ndata file: d.raw\n\n",
        );
        io::save_nifti(&v, &tmp.join("s.nii")).unwrap();
        put("nifti", "sphere.nii", &file("s.nii"));
        io::save_nifti(&v, &tmp.join("s.nii.gz")).unwrap();
        put("nifti", "sphere.nii.gz", &file("s.nii.gz"));
        io::save_den(&v, &tmp.join("s.den")).unwrap();
        put("den", "sphere.den", &file("s.den"));
        let slices = io::save_dicom_series(&v, &tmp.join("series"), -1024.0).unwrap();
        put("dicom", "sphere_slice.dcm", &std::fs::read(&slices[3]).unwrap());
        put("tf_json", "bone.json", &std::fs::read(assets.join("tf/bone.json")).unwrap());
        put("dtrack", "walk.trace", &std::fs::read(assets.join("traces/walk.trace")).unwrap());
        put("wall_toml", "wall.toml", &std::fs::read(assets.join("walls/wall.toml")).unwrap());
        put("codecs", "zeros", &[8, 8, 5, 0, 0, 0, 0]);
        let rgba: Vec<u8> = (0..8 * 8 * 4).map(|k| (k * 7 % 256) as u8).collect();
        let mut jpeg = vec![7, 7, 2];
        jpeg.extend(net::codec::encode_color(&rgba, 8, 8, net::wire::ColorCodec::Jpeg(85)));
        put("codecs", "jpeg8x8", &jpeg);
        // Messages: a handshake, a request, and a real frame pair (color, depth, normals).
        use net::wire::{Hello, Kind, Message};
        let hello = Message::new(
            Kind::Hello,
            &Hello { version: 1, client: "c".into(), token: Some("t".into()), acks: true },
            vec![],
        );
        put("wire", "hello", &hello.to_bytes());
        let cam = reprojection::Camera::orbit(0.87, 10.0, 10.0, 0.0, 1.0, 45.0, reprojection::Viewport::new(8, 8));
        let eye =
            net::wire::EyeView { eye: reprojection::Eye::Mono, view: cam.view, proj: cam.proj, viewport: cam.viewport };
        let req = net::wire::RenderRequest {
            timestamp_ns: 1,
            request: 1,
            eyes: vec![eye],
            heuristic: reprojection::DepthHeuristic::Entry,
            lighting: reprojection::Lighting::Display,
            acked: Vec::new(),
            step: None,
        };
        put("wire", "request", &Message::new(Kind::RenderRequest, &req, vec![]).to_bytes());
        let r = render_backend::Renderer::new(
            std::sync::Arc::new(v),
            &render_backend::TransferFunction::from_spec("iso").unwrap(),
            Default::default(),
            render_backend::BackendKind::Reference,
        )
        .unwrap();
        let f = reprojection::FrameSource::render_frame(&r, &cam, req.heuristic, req.lighting).unwrap();
        let codecs = [
            (net::wire::ColorCodec::Snappy, net::wire::DepthCodec::PredictSnappy),
            (net::wire::ColorCodec::Raw, net::wire::DepthCodec::Raw),
            (net::wire::ColorCodec::Jpeg(85), net::wire::DepthCodec::PredictSnappy),
        ];
        for (k, (cc, dc)) in codecs.into_iter().enumerate() {
            let pair = net::server::encode_frame_pair(&req, 0, &[(f.clone(), 1.0)], cc, dc);
            put("wire", &format!("pair{k}"), &pair.to_bytes());
        }
    }
}
