//! The render server and client over real TCP on loopback, with the real CPU ray caster.

use glam::DMat4;
use net::client::{Client, ClientConfig};
use net::link::LinkParams;
use net::server::{Server, ServerConfig, Stage};
use net::wire::{self, ColorCodec, ErrorMsg, EyeView, FramePairHeader, Hello, Kind, Message, RenderRequest};
use render_backend::catalog::VolumeCatalog;
use render_backend::cpu::CpuConfig;
use render_backend::{BackendKind, RenderSettings};
use reprojection::{Camera, DepthHeuristic, Eye, Viewport};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

fn catalog() -> Arc<VolumeCatalog> {
    Arc::new(VolumeCatalog::new(
        vec!["builtin:sphere:32".into(), "builtin:marschner-lobb:32".into()],
        None,
        "iso".into(),
        RenderSettings::default(),
        BackendKind::Cpu(CpuConfig::default()),
    ))
}

async fn server(cfg: ServerConfig) -> Server {
    Server::start(ServerConfig { bind: "127.0.0.1:0".parse().unwrap(), ..cfg }, catalog()).await.unwrap()
}

fn stereo(ts: u64, size: u32) -> RenderRequest {
    stereo_at(ts, size, 1.0)
}

/// `dist`: a multiple of the view-all distance (below ~0.5 the volume fills the frame, so no
/// crop makes it smaller).
fn stereo_at(ts: u64, size: u32, dist: f64) -> RenderRequest {
    let vp = Viewport::new(size, size);
    let eye = |yaw: f64, eye: Eye| {
        let c = Camera::orbit(0.87, yaw, 10.0, 0.0, dist, 45.0, vp);
        EyeView { eye, view: c.view, proj: c.proj, viewport: vp }
    };
    RenderRequest {
        timestamp_ns: ts,
        request: ts,
        eyes: vec![eye(-1.0, Eye::Left), eye(1.0, Eye::Right)],
        heuristic: DepthHeuristic::Entry,
        lighting: Default::default(),
        acked: Vec::new(),
        step: None,
    }
}

async fn wait_until(what: &str, secs: u64, mut f: impl FnMut() -> bool) {
    let end = Instant::now() + Duration::from_secs(secs);
    while !f() {
        assert!(Instant::now() < end, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

async fn hello(addr: std::net::SocketAddr, version: u32) -> TcpStream {
    let mut s = TcpStream::connect(addr).await.unwrap();
    let h = Hello { version, client: "raw".into(), token: None, acks: false };
    wire::write_message(&mut s, &Message::new(Kind::Hello, &h, vec![])).await.unwrap();
    s
}

/// Reads until the server closes; true if it did within `secs`.
async fn closed_by_server(s: &mut TcpStream, secs: u64) -> bool {
    let mut buf = vec![0u8; 1 << 16];
    let end = Instant::now() + Duration::from_secs(secs);
    while Instant::now() < end {
        match tokio::time::timeout(Duration::from_millis(200), s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            _ => {}
        }
    }
    false
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stereo_request_gets_a_pair_for_its_timestamp() {
    let srv = server(ServerConfig::default()).await;
    let client = Client::spawn(ClientConfig::new(srv.local_addr()));
    client.request(stereo(42, 64));
    wait_until("a frame pair", 20, || client.slot().latest().is_some()).await;
    let pair = client.slot().latest().unwrap();
    assert_eq!(pair.timestamp_ns, 42);
    assert_eq!(pair.eyes.iter().map(|f| f.eye).collect::<Vec<_>>(), [Eye::Left, Eye::Right]);
    for f in &pair.eyes {
        assert_eq!(f.timestamp_ns, 42);
        assert!(f.depth_coverage() > 0.1, "the sphere should be in view");
    }
    // The two eyes were rendered from different poses, so their images differ.
    assert_ne!(pair.eyes[0].color, pair.eyes[1].color);
    assert_eq!(client.stats().scenes.lock().unwrap().len(), 2);
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queued_requests_merge_to_the_newest() {
    let srv = server(ServerConfig::default()).await;
    let mut s = hello(srv.local_addr(), wire::VERSION).await;
    assert_eq!(wire::read_message(&mut s).await.unwrap().kind, Kind::Welcome);
    // A burst of 20 requests in one write: they all arrive while the first renders.
    let mut burst = Vec::new();
    for ts in 1..=20 {
        burst.extend(Message::new(Kind::RenderRequest, &stereo(ts, 192), vec![]).to_bytes());
    }
    s.write_all(&burst).await.unwrap();
    let mut seen = Vec::new();
    while seen.last() != Some(&20) {
        let m = tokio::time::timeout(Duration::from_secs(20), wire::read_message(&mut s)).await.unwrap().unwrap();
        seen.push(m.decode::<FramePairHeader>().unwrap().timestamp_ns);
    }
    assert!(seen.windows(2).all(|w| w[0] < w[1]), "replies out of order: {seen:?}");
    assert!(seen.len() < 10, "requests were not merged: {seen:?}");
    assert!(srv.stats().requests_merged.load(Ordering::Relaxed) >= 10);
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sending_one_pair_overlaps_rendering_the_next() {
    let srv = server(ServerConfig { color_codec: ColorCodec::Raw, ..ServerConfig::default() }).await;
    let client = Client::spawn(ClientConfig::new(srv.local_addr()));
    // Keep a new request waiting at all times, as a head-tracked display does.
    let end = Instant::now() + Duration::from_secs(30);
    let mut ts = 0;
    while client.stats().pairs_received.load(Ordering::Relaxed) < 10 {
        assert!(Instant::now() < end, "timed out waiting for ten pairs");
        ts += 1;
        client.request(stereo(ts, 384));
        tokio::time::sleep(Duration::from_millis(3)).await;
    }
    let spans = srv.stats().spans();
    let overlaps = spans
        .iter()
        .filter(|s| s.stage == Stage::Send)
        .filter(|send| {
            spans.iter().any(|r| {
                r.stage == Stage::Render
                    && r.timestamp_ns > send.timestamp_ns
                    && r.start < send.end
                    && r.end > send.start
            })
        })
        .count();
    assert!(overlaps >= 1, "no send overlapped a later render: {spans:?}");
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_clients_are_cut_off_alone() {
    let srv = server(ServerConfig {
        write_timeout: Duration::from_millis(500),
        color_codec: ColorCodec::Raw,
        ..ServerConfig::default()
    })
    .await;
    let addr = srv.local_addr();
    let good = Client::spawn(ClientConfig::new(addr));
    let mut ts = 0u64;
    let mut tick = |c: &Client| {
        ts += 1;
        c.request(stereo(ts, 256));
    };
    tick(&good);
    wait_until("the good client's first pair", 20, || good.stats().pairs_received.load(Ordering::Relaxed) >= 1).await;

    // Garbage: an HTTP request reads as a 542 MB length.
    let mut g = TcpStream::connect(addr).await.unwrap();
    g.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    assert!(closed_by_server(&mut g, 5).await, "garbage not cut off");
    // A huge length after a valid hello.
    let mut h = hello(addr, wire::VERSION).await;
    let _ = wire::read_message(&mut h).await.unwrap();
    h.write_all(&[0xff, 0xff, 0xff, 0x7f, 5]).await.unwrap();
    assert!(closed_by_server(&mut h, 5).await, "huge length not cut off");
    // A wrong protocol version gets an error that says so.
    let mut v = hello(addr, 99).await;
    let m = wire::read_message(&mut v).await.unwrap();
    assert_eq!(m.kind, Kind::Error);
    assert!(m.decode::<ErrorMsg>().unwrap().message.contains("version 99"));
    assert!(closed_by_server(&mut v, 5).await);
    // An unknown message kind after the handshake.
    let mut k = hello(addr, wire::VERSION).await;
    let _ = wire::read_message(&mut k).await.unwrap();
    k.write_all(&[6, 0, 0, 0, 99, 0, 0, 0, 0, 0]).await.unwrap();
    assert!(closed_by_server(&mut k, 5).await, "unknown kind not cut off");
    // A truncated message: the length promises 1000 bytes, 10 arrive, then the client goes.
    let dropped = srv.stats().clients_dropped.load(Ordering::Relaxed);
    let mut t = hello(addr, wire::VERSION).await;
    let _ = wire::read_message(&mut t).await.unwrap();
    t.write_all(&[0xe8, 0x03, 0, 0, 5, 1, 2, 3, 4, 5]).await.unwrap();
    drop(t);
    // A hang guard, not a time limit: under CI load (the rate-control test renders beside it)
    // 5 s was once not enough for the session to be reaped.
    wait_until("the truncated client to be dropped", 20, || {
        srv.stats().clients_dropped.load(Ordering::Relaxed) > dropped
    })
    .await;
    // A slow reader: asks for big raw frames (close, so the volume fills them and nothing is
    // cropped) and never reads them.
    let dropped = srv.stats().clients_dropped.load(Ordering::Relaxed);
    let mut slow = hello(addr, wire::VERSION).await;
    let _ = wire::read_message(&mut slow).await.unwrap();
    for i in 0..12 {
        let m = Message::new(Kind::RenderRequest, &stereo_at(1000 + i, 1024, 0.3), vec![]);
        if slow.write_all(&m.to_bytes()).await.is_err() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    wait_until("the slow reader to be dropped", 20, || srv.stats().clients_dropped.load(Ordering::Relaxed) > dropped)
        .await;

    // Meanwhile the good client was never disconnected and still gets frames.
    let before = good.stats().pairs_received.load(Ordering::Relaxed);
    for _ in 0..5 {
        tick(&good);
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    wait_until("more pairs for the good client", 20, || good.stats().pairs_received.load(Ordering::Relaxed) > before)
        .await;
    assert_eq!(good.stats().connects.load(Ordering::Relaxed), 1, "the good client had to reconnect");
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_client_reconnects_when_the_server_returns() {
    let srv = server(ServerConfig::default()).await;
    let addr = srv.local_addr();
    let client = Client::spawn(ClientConfig { backoff_max: Duration::from_millis(200), ..ClientConfig::new(addr) });
    client.request(stereo(1, 48));
    wait_until("a first pair", 20, || client.stats().pairs_received.load(Ordering::Relaxed) >= 1).await;
    srv.shutdown().await;
    wait_until("the client to notice", 10, || !client.stats().connected.load(Ordering::Relaxed)).await;
    // The display still has the last pair to reproject.
    assert_eq!(client.slot().latest().unwrap().timestamp_ns, 1);
    client.request(stereo(2, 48));
    let srv = Server::start(ServerConfig { bind: addr, ..ServerConfig::default() }, catalog()).await.unwrap();
    wait_until("a pair from the new server", 20, || client.slot().latest().is_some_and(|p| p.timestamp_ns == 2)).await;
    assert!(client.stats().connects.load(Ordering::Relaxed) >= 2);
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_guard_non_loopback_binds_and_sessions() {
    let err =
        Server::start(ServerConfig { bind: "0.0.0.0:0".parse().unwrap(), ..ServerConfig::default() }, catalog()).await;
    assert!(matches!(err, Err(net::server::ServerError::TokenRequired(_))));
    let srv = server(ServerConfig { token: Some("s3cret".into()), ..ServerConfig::default() }).await;
    let wrong = Client::spawn(ClientConfig { token: Some("guess".into()), ..ClientConfig::new(srv.local_addr()) });
    wait_until("the refusal", 10, || {
        wrong.stats().last_error.lock().unwrap().as_deref().is_some_and(|e| e.contains("token"))
    })
    .await;
    assert_eq!(wrong.stats().connects.load(Ordering::Relaxed), 0);
    let right = Client::spawn(ClientConfig { token: Some("s3cret".into()), ..ClientConfig::new(srv.local_addr()) });
    right.request(stereo(7, 32));
    wait_until("a pair with the right token", 20, || right.slot().latest().is_some()).await;
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulated_latency_delays_frames() {
    let srv = server(ServerConfig::default()).await;
    let client = Client::spawn(ClientConfig {
        uplink: LinkParams::latency(60.0),
        downlink: LinkParams::latency(60.0),
        ..ClientConfig::new(srv.local_addr())
    });
    wait_until("connection", 10, || client.stats().connected.load(Ordering::Relaxed)).await;
    let sent = client.now_ns();
    client.request(RenderRequest { timestamp_ns: sent, ..stereo(0, 32) });
    wait_until("the delayed pair", 20, || client.slot().latest().is_some()).await;
    let pair = client.slot().latest().unwrap();
    let rtt_ms = (pair.received_ns - sent) as f64 * 1e-6;
    assert!(rtt_ms >= 120.0, "round trip {rtt_ms} ms under the simulated 2 × 60 ms");
    let _ = DMat4::IDENTITY;
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_can_only_select_offered_scenes() {
    let data = voxwarp_tests::scratch_dir("net-data");
    let vol = render_backend::builtin::gradient(16);
    render_backend::io::save_nrrd(&vol, &data.join("ramp.nrrd"), render_backend::io::NrrdEncoding::Raw).unwrap();
    std::fs::write(data.join("../outside.raw"), [0u8; 8]).unwrap();
    let catalog = Arc::new(VolumeCatalog::new(
        vec!["builtin:sphere:32".into()],
        Some(data.clone()),
        "iso".into(),
        RenderSettings::default(),
        BackendKind::Cpu(CpuConfig::default()),
    ));
    use reprojection::Catalog;
    assert!(catalog.open("ramp.nrrd", "gray").is_ok(), "a file in the data folder opens");
    for bad in
        ["/etc/passwd", "../outside.raw", "builtin:teapot", "/usr/share/doc/libvolpack1-dev/examples/brainsmall.den"]
    {
        let e = catalog.open(bad, "iso").err().unwrap_or_else(|| panic!("{bad} must be refused"));
        assert!(e.contains(bad) || e.contains("not a scene"), "{bad}: {e}");
    }
    assert!(catalog.open("builtin:sphere:32", "/etc/passwd.json").is_err(), "clients may not name TF files");
    // Over the wire: a refused selection keeps the session and the old scene.
    let srv = Server::start(ServerConfig { bind: "127.0.0.1:0".parse().unwrap(), ..ServerConfig::default() }, catalog)
        .await
        .unwrap();
    let client =
        Client::spawn(ClientConfig { scene: Some("../outside.raw".into()), ..ClientConfig::new(srv.local_addr()) });
    client.request(stereo(5, 32));
    wait_until("a pair of the default scene", 20, || client.slot().latest().is_some()).await;
    assert_eq!(client.stats().connects.load(Ordering::Relaxed), 1);
    srv.shutdown().await;
}

/// Pairs each of `n` clients gets in `secs`, all keeping a new request waiting at all times.
async fn pairs_per_client(srv: &Server, n: usize, secs: f64) -> Vec<u64> {
    let clients: Vec<Client> = (0..n).map(|_| Client::spawn(ClientConfig::new(srv.local_addr()))).collect();
    wait_until("every client connected", 20, || clients.iter().all(|c| c.stats().connected.load(Ordering::Relaxed)))
        .await;
    let start = Instant::now();
    let mut ts = 0;
    while start.elapsed().as_secs_f64() < secs {
        ts += 1;
        for c in &clients {
            c.request(stereo(ts, 256));
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    clients.iter().map(|c| c.stats().pairs_received.load(Ordering::Relaxed)).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_take_fair_turns_on_the_render_pool() {
    let srv = server(ServerConfig::default()).await;
    let mut got = pairs_per_client(&srv, 16, 4.0).await;
    got.sort();
    let (slowest, median) = (got[0], got[got.len() / 2]);
    eprintln!("pairs per client in 4 s, sorted: {got:?}");
    // Issue 17's target: the slowest client gets at least half the median client's rate.
    // The server must be the bottleneck (each client asks 200 times a second), or this
    // shows nothing.
    assert!(median >= 4 && median < 400, "too few frames to judge, or an idle server: {got:?}");
    assert!(2 * slowest >= median, "a client starves: {got:?}");
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_server_refuses_with_a_message_and_status_counts_its_clients() {
    let srv = server(ServerConfig { max_clients: 2, ..ServerConfig::default() }).await;
    let status = || net::manager::probe(srv.local_addr(), Duration::from_secs(2));
    let s = status().await.unwrap();
    assert_eq!((s.clients, s.max_clients, s.backend.as_str(), s.token), (0, 2, "cpu", false));
    assert_eq!(s.volumes, ["builtin:sphere:32", "builtin:marschner-lobb:32"]);
    let a = Client::spawn(ClientConfig::new(srv.local_addr()));
    let b = Client::spawn(ClientConfig::new(srv.local_addr()));
    wait_until("two sessions", 10, || srv.stats().clients.load(Ordering::Relaxed) == 2).await;
    assert_eq!(status().await.unwrap().clients, 2);
    let c =
        Client::spawn(ClientConfig { backoff_max: Duration::from_millis(100), ..ClientConfig::new(srv.local_addr()) });
    wait_until("the third refused", 10, || srv.stats().clients_refused.load(Ordering::Relaxed) >= 1).await;
    let why = || c.stats().last_error.lock().unwrap().clone().unwrap_or_default();
    wait_until("the refusal reported", 10, || why().contains("server full")).await;
    assert!(why().contains("--max-clients"), "{}", why());
    assert!(!c.stats().connected.load(Ordering::Relaxed));
    // A seat comes free: the third gets in on its next try.
    drop(a);
    wait_until("the third admitted", 10, || c.stats().connected.load(Ordering::Relaxed)).await;
    c.request(stereo(1, 32));
    wait_until("its frames", 20, || c.slot().latest().is_some()).await;
    assert_eq!(srv.stats().clients.load(Ordering::Relaxed), 2);
    drop((b, c));
    srv.shutdown().await;
}

/// Issue 17, findings 1 and 2: memory before and after the handshake is bounded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversize_and_stalled_messages_are_cut_off_before_and_after_the_handshake() {
    // One mechanism at a time: the timeouts not under test are a minute, far beyond every wait
    // below, so a closed connection says which check closed it (no clock is read here).
    let long = Duration::from_secs(60);
    let only = |idle: Duration, read: Duration| ServerConfig {
        handshake_timeout: long,
        idle_timeout: idle,
        read_timeout: read,
        ..ServerConfig::default()
    };
    let claim = |len: u32, kind: Kind| {
        let mut b = len.to_le_bytes().to_vec();
        b.push(kind as u8);
        b
    };
    let srv = server(only(long, long)).await;
    // Before the token is checked a Hello may not claim more than a few KiB: a 60 MiB claim is
    // refused on its length alone, without waiting for (or buffering) the body.
    let mut s = TcpStream::connect(srv.local_addr()).await.unwrap();
    s.write_all(&claim(60 << 20, Kind::Hello)).await.unwrap();
    assert!(closed_by_server(&mut s, 2).await, "a 60 MiB hello was not refused");
    // After the handshake: a 64 MiB claim is refused at once.
    let mut s = hello(srv.local_addr(), wire::VERSION).await;
    assert_eq!(wire::read_message(&mut s).await.unwrap().kind, Kind::Welcome);
    s.write_all(&claim(64 << 20, Kind::RenderRequest)).await.unwrap();
    assert!(closed_by_server(&mut s, 2).await, "a 64 MiB request was not refused");
    srv.shutdown().await;

    // A message begun and not finished is cut off by the read timeout ...
    let srv = server(only(long, Duration::from_millis(300))).await;
    let mut s = hello(srv.local_addr(), wire::VERSION).await;
    assert_eq!(wire::read_message(&mut s).await.unwrap().kind, Kind::Welcome);
    let mut part = claim(60 << 10, Kind::RenderRequest);
    part.extend(vec![b' '; 8 << 10]);
    s.write_all(&part).await.unwrap();
    assert!(closed_by_server(&mut s, 3).await, "a stalled message pinned its session");
    wait_until("the session counted out", 5, || srv.stats().clients.load(Ordering::Relaxed) == 0).await;
    srv.shutdown().await;

    // ... and a client that says nothing at all by the idle timeout, while one that keeps
    // asking stays.
    let srv = server(only(Duration::from_millis(600), long)).await;
    let mut s = hello(srv.local_addr(), wire::VERSION).await;
    assert_eq!(wire::read_message(&mut s).await.unwrap().kind, Kind::Welcome);
    let busy = Client::spawn(ClientConfig::new(srv.local_addr()));
    let mut ts = 0;
    let idle_closed = closed_by_server(&mut s, 3);
    let keep_asking = async {
        loop {
            ts += 1;
            busy.request(stereo(ts, 16));
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    };
    let closed = tokio::select! { c = idle_closed => c, _ = keep_asking => unreachable!() };
    assert!(closed, "an idle client was kept");
    assert_eq!(busy.stats().connects.load(Ordering::Relaxed), 1, "an active client was cut off");
    assert!(busy.stats().connected.load(Ordering::Relaxed));
    srv.shutdown().await;
}

/// Issue 17, finding 5: off loopback a server needs TLS as well as the token; a client verifies
/// the server's certificate before anything (the token) is sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_is_required_off_loopback_and_clients_verify_the_server() {
    let any: std::net::SocketAddr = "0.0.0.0:0".parse().unwrap();
    let token = Some("s3cret".to_string());
    let err =
        Server::start(ServerConfig { bind: any, token: token.clone(), ..ServerConfig::default() }, catalog()).await;
    assert!(matches!(err, Err(net::server::ServerError::TlsRequired(_))), "a token alone does not do off loopback");
    let dir = voxwarp_tests::scratch_dir("tls");
    let pki = voxwarp_tests::test_pki(&dir, &["localhost", "127.0.0.1"]);
    let tls = net::tls::TlsServer::from_pem(&pki.cert, &pki.key).unwrap();
    let off = Server::start(
        ServerConfig { bind: any, token: token.clone(), tls: Some(tls.clone()), ..ServerConfig::default() },
        catalog(),
    )
    .await
    .expect("TLS and a token do");
    off.shutdown().await;

    let srv = server(ServerConfig { token: token.clone(), tls: Some(tls), ..ServerConfig::default() }).await;
    assert!(
        net::manager::probe(srv.local_addr(), Duration::from_secs(1)).await.is_err(),
        "no plain text on a TLS port"
    );
    let trusted = net::tls::TlsClient::with_ca(&pki.ca).unwrap();
    let c = |tls: Option<(net::tls::TlsClient, String)>| {
        Client::spawn(ClientConfig {
            token: token.clone(),
            tls,
            backoff_max: Duration::from_millis(100),
            ..ClientConfig::new(srv.local_addr())
        })
    };
    // By IP and by name: the certificate holds both.
    for host in ["127.0.0.1", "localhost"] {
        let good = c(Some((trusted.clone(), host.into())));
        good.request(stereo(3, 32));
        wait_until("a pair over TLS", 20, || good.slot().latest().is_some()).await;
    }
    // A name the certificate lacks, a CA that did not sign it, and no TLS at all: no session.
    let other = voxwarp_tests::test_pki(&voxwarp_tests::scratch_dir("tls-other"), &["127.0.0.1"]);
    for (tls, why) in [
        (Some((trusted.clone(), "example.org".to_string())), "certificate"),
        (Some((net::tls::TlsClient::with_ca(&other.ca).unwrap(), "127.0.0.1".into())), "certificate"),
        (None, ""),
    ] {
        let bad = c(tls);
        bad.request(stereo(4, 32));
        wait_until("the failure", 10, || bad.stats().failure.lock().unwrap().is_some()).await;
        let e = bad.stats().last_error.lock().unwrap().clone().unwrap_or_default();
        assert!(e.contains(why), "{e}");
        assert_eq!(bad.stats().connects.load(Ordering::Relaxed), 0, "{e}");
        if !why.is_empty() {
            assert_eq!(*bad.stats().failure.lock().unwrap(), Some(net::client::Failure::Tls));
        }
    }
    srv.shutdown().await;
}

/// Issue 19, first deliverable: only the rectangle the volume covers is sent, and the client's
/// frame is the server's, bit for bit (so the identity warp of the two is the same).
#[test]
fn a_cropped_frame_arrives_exactly_as_rendered_and_costs_less() {
    use net::codec;
    use net::wire::DepthCodec;
    use reprojection::{Catalog, Lighting};
    let c = catalog();
    let src = c.open("builtin:sphere:32", "iso").unwrap();
    let vp = Viewport::new(320, 200);
    let mut figures = Vec::new();
    for (view, dist, lighting) in
        [("far", 2.5, Lighting::Display), ("default", 1.0, Lighting::Server), ("near", 0.55, Lighting::Display)]
    {
        let cam = Camera::orbit(0.87, 30.0, 15.0, 0.0, dist, 45.0, vp);
        let f = src.render_frame(&cam, DepthHeuristic::Entry, lighting).unwrap();
        let mut req = stereo(9, 320);
        req.eyes.truncate(1);
        let m =
            net::server::encode_frame_pair(&req, 0, &[(f.clone(), 1.0)], ColorCodec::Snappy, DepthCodec::PredictSnappy);
        let back = net::client::decode_pair(&m).unwrap();
        let g = &back.eyes[0];
        assert_eq!(
            (&g.color, &g.depth, g.normals.as_ref().map(|n| &n.oct)),
            (&f.color, &f.depth, f.normals.as_ref().map(|n| &n.oct)),
            "{view}"
        );
        let full = codec::encode_color(&f.color, f.width, f.height, ColorCodec::Snappy).len()
            + codec::encode_depth(&f.depth, f.width, DepthCodec::PredictSnappy).len()
            + f.normals.as_ref().map_or(0, |n| codec::encode_normals(&n.oct).len());
        let r = net::crop::covered(&f);
        let area = r.area() as f64 / (320.0 * 200.0);
        let sent = m.blobs.len();
        figures.push(format!(
            "{view}: covers {:.1} %, {sent} of {full} bytes ({:.0} %)",
            100.0 * area,
            100.0 * sent as f64 / full as f64
        ));
        // Compressed, never more; uncompressed, exactly in proportion to the area (snap and the
        // depth codec already squeeze most of the empty part, so they gain less).
        assert!(sent <= full, "{view}: {sent} > {full}");
        let raw = net::server::encode_frame_pair(&req, 0, &[(f.clone(), 1.0)], ColorCodec::Raw, DepthCodec::Raw);
        let h: FramePairHeader = raw.decode().unwrap();
        let depth_bytes = match f.depth.precision() {
            reprojection::DepthPrecision::Bits8 => 1,
            reprojection::DepthPrecision::Bits16 => 2,
        };
        let px = if area < net::crop::CROP_BELOW { r.area() as usize } else { 320 * 200 };
        assert_eq!((h.eyes[0].color_len as usize, h.eyes[0].depth_len as usize), (4 * px, depth_bytes * px), "{view}");
        // The display learns which pixels hold content where the crop says so.
        let content = (area < net::crop::CROP_BELOW).then_some(reprojection::camera::ContentRect {
            x0: r.x,
            x1: r.x + r.w,
            y0: r.y,
            y1: r.y + r.h,
        });
        assert_eq!(back.content, vec![content], "{view}");
    }
    eprintln!("{}", figures.join("\n"));
}

/// The auto guard band follows the content the frames carry: a sphere inside the view needs
/// no band for a turn that keeps it inside (its overhang, measured through the wire's crop, is
/// the angle from its projected rim to the nearest edge, checked against the bounding
/// sphere's), while a close-up that fills the frame gets the whole turn.
#[test]
fn the_auto_guard_band_is_sized_by_the_content_the_frames_carry() {
    use net::wire::DepthCodec;
    use reprojection::camera::GuardBand;
    use reprojection::Catalog;
    let src = catalog().open("builtin:sphere:32", "iso").unwrap();
    let vp = Viewport::new(320, 200);
    let overhang = |dist: f64| {
        let cam = Camera::orbit(0.87, 30.0, 15.0, 0.0, dist, 45.0, vp);
        let f = src.render_frame(&cam, DepthHeuristic::Entry, Default::default()).unwrap();
        let mut req = stereo(3, 320);
        req.eyes.truncate(1);
        let m = net::server::encode_frame_pair(&req, 0, &[(f, 1.0)], ColorCodec::Snappy, DepthCodec::PredictSnappy);
        let back = net::client::decode_pair(&m).unwrap();
        back.content[0].and_then(|r| back.eyes[0].camera().content_overhang_deg(r, &cam))
    };
    // Far: 45° high at 16:10, so the edges are 22.5° up and down; the sphere's content lies
    // within its bounding sphere's angular radius of the centre.
    let far = overhang(2.5).expect("a far sphere is cropped, inside the frame");
    let view_all = 0.87 / (22.5f64).to_radians().sin();
    let bound = (0.87 / (2.5 * view_all)).asin().to_degrees();
    assert!(far < bound - 22.5 + 0.5, "far: {far:.2}° (the bounding sphere: {:.2}°)", bound - 22.5);
    assert!(far > -22.5, "far: {far:.2}°");
    let turn = |o| GuardBand::Auto.margin_deg(30.0, 150.0, o);
    assert_eq!(turn(Some(far)), 0.0, "far: {far:.2}° inside");
    // Nearer, a few degrees inside: a fast turn (9°) gets the part of it that can reach past.
    let near = overhang(0.55).expect("inside the frame at 0.55");
    assert!((-10.0..0.0).contains(&near), "near: {near:.2}°");
    assert_eq!(turn(Some(near)), 0.0, "near: {near:.2}° inside a 4.5° turn");
    assert_eq!(GuardBand::Auto.margin_deg(60.0, 150.0, Some(near)), (9.0 + near).ceil());
    // A close-up: the sphere fills the frame (sent whole, or touching the border): unknown.
    let close = overhang(0.3);
    assert_eq!(close, None, "close: {close:?}");
    assert_eq!(turn(close), 5.0);
}

#[test]
fn a_rectangle_outside_its_frame_is_refused_with_a_reason() {
    use net::wire::DepthCodec;
    use reprojection::Catalog;
    let src = catalog().open("builtin:sphere:32", "iso").unwrap();
    let cam = Camera::orbit(0.87, 0.0, 0.0, 0.0, 2.5, 45.0, Viewport::new(64, 64));
    let f = src.render_frame(&cam, DepthHeuristic::Entry, Default::default()).unwrap();
    let mut req = stereo(5, 64);
    req.eyes.truncate(1);
    let m = net::server::encode_frame_pair(&req, 0, &[(f, 1.0)], ColorCodec::Snappy, DepthCodec::PredictSnappy);
    let mut h: FramePairHeader = m.decode().unwrap();
    let r = h.eyes[0].crop.expect("a far sphere is cropped");
    h.eyes[0].crop = Some(net::crop::Rect { x: 64 - r.w / 2, ..r });
    let bad = Message::new(Kind::FramePair, &h, m.blobs.clone());
    let e = net::client::decode_pair(&bad).unwrap_err().to_string();
    assert!(e.contains("outside its 64x64 frame"), "{e}");
    // An empty frame travels as an empty rectangle.
    let cam = Camera::orbit(0.87, 0.0, 90.0, 0.0, 1.0, 45.0, Viewport::new(32, 32));
    let mut empty = src.render_frame(&cam, DepthHeuristic::Entry, Default::default()).unwrap();
    empty.color.fill(0);
    empty.depth = reprojection::DepthBuffer::new(empty.depth.precision(), 32 * 32);
    let mut req = stereo(6, 32);
    req.eyes.truncate(1);
    let m =
        net::server::encode_frame_pair(&req, 0, &[(empty.clone(), 1.0)], ColorCodec::Snappy, DepthCodec::PredictSnappy);
    let h: FramePairHeader = m.decode().unwrap();
    assert_eq!(h.eyes[0].crop.map(|r| r.area()), Some(0));
    let back = net::client::decode_pair(&m).unwrap();
    assert_eq!((&back.eyes[0].color, &back.eyes[0].depth), (&empty.color, &empty.depth));
}

/// Issue 19's lossy colour: JPEG of the premultiplied RGB, with alpha, depth and normals
/// lossless. On a rendered frame (`builtin:marschner-lobb:32`, 320×200) quality 85 must reach
/// the 40 dB against the lossless colour and 95 must reach 45 dB (measured 43.1 and
/// 48.7 dB); a corrupt or misdeclared stream is refused with a reason.
#[test]
fn jpeg_colour_stays_within_its_bound_and_corrupt_streams_are_refused() {
    use net::wire::DepthCodec;
    use reprojection::{Catalog, Lighting};
    let c = catalog();
    let src = c.open("builtin:marschner-lobb:32", "ramp").unwrap();
    let cam = Camera::orbit(0.87, 30.0, 15.0, 0.0, 0.7, 45.0, Viewport::new(320, 200));
    let mut req = stereo(9, 320);
    req.eyes.truncate(1);
    for (q, bound) in [(85u8, 40.0), (95, 45.0)] {
        for lighting in [Lighting::Server, Lighting::Display] {
            let f = src.render_frame(&cam, DepthHeuristic::Entry, lighting).unwrap();
            let m = net::server::encode_frame_pair(
                &req,
                0,
                &[(f.clone(), 1.0)],
                ColorCodec::Jpeg(q),
                DepthCodec::PredictSnappy,
            );
            let g = net::client::decode_pair(&m).unwrap().eyes.remove(0);
            let psnr = reprojection::metrics::psnr_masked(&g.color, &f.color, |_| true);
            eprintln!("jpeg q{q} {lighting:?}: {psnr:.1} dB, {} of {} bytes", m.blobs.len(), f.color.len());
            assert!(psnr >= bound, "q{q}: {psnr:.1} dB");
            assert_eq!(g.depth, f.depth);
            assert!(g
                .color
                .chunks(4)
                .zip(f.color.chunks(4))
                .all(|(a, b)| a[3] == b[3] && a[..3].iter().all(|&c| c <= a[3])));
            assert_eq!(g.normals.map(|n| n.oct), f.normals.map(|n| n.oct));
        }
    }
    // Corrupt the JPEG stream inside a real pair: that pair is refused, with a reason.
    let f = src.render_frame(&cam, DepthHeuristic::Entry, Lighting::Server).unwrap();
    let m = net::server::encode_frame_pair(&req, 0, &[(f, 1.0)], ColorCodec::Jpeg(85), DepthCodec::PredictSnappy);
    let mut bad = m.clone();
    for b in &mut bad.blobs[4..200] {
        *b = 0xff;
    }
    let e = net::client::decode_pair(&bad).unwrap_err().to_string();
    assert!(e.contains("corrupt JPEG"), "{e}");
    let wrong = net::codec::decode_color(
        &net::codec::encode_color(&[9; 64], 4, 4, ColorCodec::Jpeg(80)),
        2,
        8,
        ColorCodec::Jpeg(80),
    );
    let e = wrong.unwrap_err().to_string();
    assert!(e.contains("corrupt JPEG"), "{e}");
}

/// Rate control on the link simulator (issue 19): a 20 Mbit/s link that carries fewer pairs than
/// the client asks for (lossless 384² stereo at 90 Hz, each way 20 ms). With acks the server's
/// rendered and delivered rates converge: over 5 s after a 2 s settle, received/rendered ≥ 0.95,
/// and the pairs shown are young (measured 260 ms). Without acks the server renders ahead until
/// the link's queue is full, and TCP's backpressure then evens the rates too, but a full queue
/// late: the pairs shown are over 3 s old. Quality trading is off here (target 0 pairs/s), so the
/// window alone does this.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rate_control_renders_what_a_20_mbit_link_carries() {
    let rate = net::rate::RateConfig { max_mbit: None, target_fps: 0.0, auto_color: false };
    let srv = server(ServerConfig { rate, ..ServerConfig::default() }).await;
    let link = LinkParams { latency_ms: 20.0, jitter: 0.0, bandwidth_mbit: Some(20.0) };
    let mut results = Vec::new();
    for acks in [true, false] {
        let c =
            Client::spawn(ClientConfig { uplink: link, downlink: link, acks, ..ClientConfig::new(srv.local_addr()) });
        let (settle, measure) = (Duration::from_secs(2), Duration::from_secs(5));
        let t0 = Instant::now();
        let mut start = None;
        let (mut ages, mut last) = (Vec::new(), 0);
        let mut k = 0;
        while t0.elapsed() < settle + measure {
            k += 1;
            c.request(stereo_at(c.now_ns(), 384, 0.7 + 0.001 * (k % 50) as f64));
            if start.is_none() && t0.elapsed() >= settle {
                start = Some((
                    srv.stats().frames_rendered.load(Ordering::Relaxed),
                    c.stats().pairs_received.load(Ordering::Relaxed),
                ));
            }
            if let Some(p) = c.slot().latest().filter(|p| start.is_some() && p.timestamp_ns != last) {
                last = p.timestamp_ns;
                ages.push(p.received_ns.saturating_sub(p.timestamp_ns) as f64 / 1e6);
            }
            tokio::time::sleep(Duration::from_millis(11)).await;
        }
        let (r0, c0) = start.unwrap();
        let rendered = srv.stats().frames_rendered.load(Ordering::Relaxed) - r0;
        let received = c.stats().pairs_received.load(Ordering::Relaxed) - c0;
        ages.sort_by(f64::total_cmp);
        let age = ages[ages.len() / 2];
        let ratio = received as f64 / rendered.max(1) as f64;
        println!(
            "acks {acks}: rendered {rendered}, received {received} ({ratio:.2}), age p50 {age:.0} ms, {:?}",
            srv.stats().rate.lock().unwrap()
        );
        results.push((ratio, age, received));
        drop(c);
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let ((on, age_on, got_on), (_, age_off, _)) = (results[0], results[1]);
    assert!(got_on >= 60, "too few pairs to judge: {got_on}");
    assert!(on >= 0.95, "with acks, rendered and delivered differ: received/rendered {on:.2}");
    assert!(
        age_on * 3.0 < age_off,
        "with acks pairs are {age_on:.0} ms old, without {age_off:.0} ms: the link's queue isn't what ages them"
    );
    srv.shutdown().await;
}
