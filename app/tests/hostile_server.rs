//! A server that misbehaves, written here on the real wire protocol over loopback: between
//! good frame pairs it sends pairs with no eyes, an eye of the wrong size, a repeated
//! timestamp and truncated blobs, and now and then it cuts a message off mid-way. `voxwarp
//! view` must refuse each bad pair with a logged reason, never panic or hang, and keep
//! displaying.

use glam::DVec3;
use net::server::encode_frame_pair;
use net::wire::{self, ColorCodec, DepthCodec, FramePairHeader, Kind, Message, RenderRequest, Welcome};
use reprojection::{Camera, DepthPrecision, DepthRange, Frame25D, Look};
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use tokio::io::AsyncWriteExt;
use tokio::net::TcpListener;

/// A frame for the request's first eye: a lit square in the middle at mid depth.
fn frame(req: &RenderRequest) -> Frame25D {
    let e = &req.eyes[0];
    let cam = Camera { view: e.view, proj: e.proj, viewport: e.viewport };
    let range = DepthRange::of_box(&cam.view_proj(), DVec3::splat(-0.5), DVec3::splat(0.5))
        .unwrap_or(DepthRange { near: 0.2, far: 0.8 });
    let mut f = Frame25D::empty(&cam, DepthPrecision::Bits16, range);
    let (w, h) = (f.width as usize, f.height as usize);
    for y in h / 4..3 * h / 4 {
        for x in w / 4..3 * w / 4 {
            let i = y * w + x;
            f.color[i * 4..i * 4 + 4].copy_from_slice(&[200, 120, 40, 255]);
            f.depth.set_code(i, DepthPrecision::Bits16.quantize(0.5));
        }
    }
    f.eye = e.eye;
    f
}

/// The FramePair a real server would send for `req` (its own encoder), at timestamp `ts`,
/// after `mutate` has edited the header and blobs.
fn pair(req: &RenderRequest, ts: u64, mutate: impl FnOnce(&mut FramePairHeader, &mut Vec<u8>)) -> Message {
    let req = RenderRequest { timestamp_ns: ts, ..req.clone() };
    let m = encode_frame_pair(&req, 0, &[(frame(&req), 1.0)], ColorCodec::Snappy, DepthCodec::PredictSnappy);
    let (mut h, mut blobs): (FramePairHeader, _) = (m.decode().unwrap(), m.blobs);
    mutate(&mut h, &mut blobs);
    Message::new(Kind::FramePair, &h, blobs)
}

async fn hostile(listener: TcpListener, sent_bad: Arc<AtomicU64>, look: Option<Look>) {
    let mut n = 0u64;
    loop {
        let Ok((sock, _)) = listener.accept().await else { return };
        let (mut rd, mut wr) = sock.into_split();
        let Ok(_hello) = wire::read_message(&mut rd).await else { continue };
        let welcome = Welcome { version: wire::VERSION, server: "hostile".into(), scenes: vec!["x".into()], look };
        if wire::write_message(&mut wr, &Message::new(Kind::Welcome, &welcome, vec![])).await.is_err() {
            continue;
        }
        let mut last_ts = 0;
        while let Ok(m) = wire::read_message(&mut rd).await {
            if m.kind != Kind::RenderRequest {
                continue;
            }
            let req: RenderRequest = m.decode().unwrap();
            n += 1;
            let msg = match n % 6 {
                1 => pair(&req, req.timestamp_ns, |h, b| {
                    h.eyes.clear();
                    b.clear();
                }),
                2 => pair(&req, req.timestamp_ns, |h, _| {
                    h.eyes[0].width /= 2;
                    h.eyes[0].viewport.w = h.eyes[0].width as f64 * 2.0;
                }),
                3 => pair(&req, last_ts, |_, _| {}),
                4 if (n / 6) % 2 == 0 => pair(&req, req.timestamp_ns, |_, b| b.truncate(b.len() / 2)),
                // Deferred shading's blob: a shading model with garbage for normals.
                4 => pair(&req, req.timestamp_ns, |h, b| {
                    h.eyes[0].shading = Some(Default::default());
                    h.eyes[0].normal_len = 16;
                    b.extend_from_slice(&[0xff; 16]);
                }),
                _ => {
                    last_ts = req.timestamp_ns;
                    pair(&req, req.timestamp_ns, |_, _| {})
                }
            };
            if n % 6 != 0 && n % 6 != 5 {
                sent_bad.fetch_add(1, Ordering::Relaxed);
            }
            if wire::write_message(&mut wr, &msg).await.is_err() {
                break;
            }
            // Every 40th request: half a message, then the connection goes.
            if n % 40 == 0 {
                let bytes = pair(&req, req.timestamp_ns, |_, _| {}).to_bytes();
                let _ = wr.write_all(&bytes[..bytes.len() / 2]).await;
                break;
            }
        }
    }
}

#[test]
fn a_hostile_server_cannot_crash_or_freeze_the_display() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let listener = rt.block_on(TcpListener::bind("127.0.0.1:0")).unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let sent_bad = Arc::new(AtomicU64::new(0));
    rt.spawn(hostile(listener, sent_bad.clone(), None));
    let out = std::env::temp_dir().join(format!("voxwarp-hostile-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["view", "--connect", &addr, "--mode", "headless", "--seconds", "3", "--size", "48x32"])
        .args(["--latency", "0", "--out", out.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    // Each kind of bad pair is refused with its reason.
    for reason in ["needs 1 or 2 eyes", "its viewport", "repeats or precedes", "the header announces"] {
        assert!(stderr.contains(reason), "no refusal saying '{reason}' in:\n{stderr}");
    }
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let refused = r["pairs_refused"].as_u64().unwrap();
    assert!(refused >= 8, "{r}");
    assert!(refused <= sent_bad.load(Ordering::Relaxed), "only bad pairs are refused: {r}");
    // It kept displaying: every vsync of the run showed the last good pair.
    let vsyncs = r["displayed_frames"].as_u64().unwrap() + r["missed_vsyncs"].as_u64().unwrap();
    assert!(r["displayed_frames"].as_u64().unwrap() * 10 >= vsyncs * 9, "{r}");
    assert!(r["pairs_received"].as_u64().unwrap() > 10, "{r}");
}

/// A server whose Welcome claims a look no server renders (a step of 1e-9 voxels, which a
/// viewer's ground truth would take hours to follow) is refused with the reason, and the
/// viewer gives up at its connect timeout instead of rendering with it.
#[test]
fn a_server_that_claims_an_absurd_look_is_refused_with_the_reason() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let listener = rt.block_on(TcpListener::bind("127.0.0.1:0")).unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let look = Look {
        interp: reprojection::Interp::Trilinear,
        compositing: reprojection::Compositing::FrontToBack,
        shading: None,
        gradient: Default::default(),
        step_voxels: 1e-9,
        early_termination: 0.99,
        preintegrated: false,
    };
    rt.spawn(hostile(listener, Arc::new(AtomicU64::new(0)), Some(look)));
    let out = std::env::temp_dir().join(format!("voxwarp-hostile-look-{}", std::process::id()));
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["view", "--connect", &addr, "--mode", "headless", "--seconds", "1", "--size", "48x32"])
        .args(["--volume", "builtin:sphere:16", "--connect-timeout", "2", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains("step 0.000000001 voxels outside [1/64, 64]"), "{stderr}");
}
