//! The render server (thesis 6.3.1): per client a reader that merges render requests (only the
//! newest waits), a render stage, and a compress-and-send stage that runs concurrently with the
//! render stage, so sending frame N overlaps rendering frame N+1.
//!
//! Per client at most one request waits, one pair is rendered, one waits for the sender and one
//! is sent: memory per client is bounded. Before the token is checked a client may send 4 KiB,
//! after it 64 KiB per message, within the idle and read timeouts; `max_clients` bounds the
//! sessions, and sessions take fair turns at rendering. A client that misbehaves — wrong
//! handshake, oversize, stalled or garbled message, a reader that stops reading — is
//! disconnected with the reason logged; the others are not affected.

use crate::codec;
use crate::rate::{RateConfig, RateControl, RateSnapshot};
use crate::tls::{Reader, TlsServer, Writer};
use crate::wire::{
    self, Ack, ColorCodec, DepthCodec, ErrorCode, ErrorMsg, EyeFrameHeader, FramePairHeader, Hello, Kind, Message,
    RenderRequest, SelectScene, ServerStatus, SetTransferFunction, Welcome, WireError,
};
pub use reprojection::Catalog;
use reprojection::{Camera, Frame25D, FrameSource};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use subtle::ConstantTimeEq;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch, Notify, Semaphore};

#[derive(Clone, Debug)]
pub struct ServerConfig {
    pub bind: SocketAddr,
    /// Required when `bind` is not a loopback address.
    pub token: Option<String>,
    /// Sessions over TLS; required, with the token, when `bind` is not a loopback address.
    pub tls: Option<TlsServer>,
    /// Empty: `voxwarp@HOST:PORT`, with the port bound.
    pub name: String,
    pub handshake_timeout: Duration,
    /// A client that takes longer than this to accept one frame pair is cut off.
    pub write_timeout: Duration,
    /// After the handshake: a client that sends nothing for this long is cut off (a display
    /// asks every vsync) ...
    pub idle_timeout: Duration,
    /// ... and so is one that starts a message and does not finish it within this.
    pub read_timeout: Duration,
    pub color_codec: ColorCodec,
    pub depth_codec: DepthCodec,
    /// Largest viewport side a request may ask for.
    pub max_viewport: u32,
    /// Makes this server slower by this fraction of each render's time (0: as fast as it is),
    /// to test a display against servers of unequal speed.
    pub slowdown: f64,
    /// Sessions past the handshake; one more is refused with a message.
    pub max_clients: u32,
    /// Frame pairs rendered at once, over all sessions. Sessions queue for these turns in
    /// order (a fair semaphore), so none starves. One per core: measured here (2 cores, 16
    /// clients, small frames) 1 turn gave 25 % fewer pairs than 2, and 64 no more than 2.
    pub render_turns: usize,
    /// What Status and the mDNS announcement say the backend is: `cpu`, `gpu`, `mpi`.
    pub backend: String,
    /// Rate control for clients that acknowledge pairs ([`crate::rate`]).
    pub rate: RateConfig,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1:7420".parse().expect("a socket address"),
            token: None,
            tls: None,
            name: format!("voxwarp {}", env!("CARGO_PKG_VERSION")),
            handshake_timeout: Duration::from_secs(5),
            write_timeout: Duration::from_secs(5),
            idle_timeout: Duration::from_secs(30),
            read_timeout: Duration::from_secs(5),
            color_codec: ColorCodec::Snappy,
            depth_codec: DepthCodec::PredictSnappy,
            max_viewport: 8192,
            slowdown: 0.0,
            max_clients: 16,
            render_turns: std::thread::available_parallelism().map_or(2, |n| n.get()),
            backend: "cpu".into(),
            rate: RateConfig { max_mbit: None, target_fps: 30.0, auto_color: false },
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("binding {0} (not loopback) requires a shared token (--token)")]
    TokenRequired(SocketAddr),
    #[error("binding {0} (not loopback) requires TLS (--tls-cert and --tls-key): the token must not cross the network in the clear")]
    TlsRequired(SocketAddr),
    #[error("cannot listen on {0}: {1}")]
    Bind(SocketAddr, std::io::Error),
}

/// What a pipeline stage did when; for tests and benchmarks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Render,
    Send,
}

#[derive(Clone, Copy, Debug)]
pub struct Span {
    pub stage: Stage,
    pub timestamp_ns: u64,
    pub start: Instant,
    pub end: Instant,
}

#[derive(Default)]
pub struct ServerStats {
    pub frames_rendered: AtomicU64,
    pub frames_sent: AtomicU64,
    pub requests_merged: AtomicU64,
    pub clients_accepted: AtomicU64,
    pub clients_dropped: AtomicU64,
    /// Refused because the server was full.
    pub clients_refused: AtomicU64,
    /// Sessions past the handshake now.
    pub clients: AtomicU32,
    /// Acks received (clients that acknowledge pairs).
    pub pairs_acked: AtomicU64,
    /// The rate controller of the session that sent last.
    pub rate: Mutex<Option<RateSnapshot>>,
    spans: Mutex<Vec<Span>>,
}

const MAX_SPANS: usize = 4096;

impl ServerStats {
    fn span(&self, s: Span) {
        if let Ok(mut v) = self.spans.lock() {
            if v.len() >= MAX_SPANS {
                v.remove(0);
            }
            v.push(s);
        }
    }

    /// The most recent stage spans, oldest first.
    pub fn spans(&self) -> Vec<Span> {
        self.spans.lock().map(|v| v.clone()).unwrap_or_default()
    }
}

pub struct Server {
    addr: SocketAddr,
    name: String,
    stats: Arc<ServerStats>,
    /// `Some(reason)` once stopping: an empty reason ends sessions quietly, any other is sent to
    /// every client as an error first.
    stop: watch::Sender<Option<String>>,
    task: tokio::task::JoinHandle<()>,
}

impl Server {
    /// Binds and starts accepting clients on the current tokio runtime.
    pub async fn start(cfg: ServerConfig, catalog: Arc<dyn Catalog>) -> Result<Server, ServerError> {
        if !cfg.bind.ip().is_loopback() && cfg.token.as_deref().is_none_or(str::is_empty) {
            return Err(ServerError::TokenRequired(cfg.bind));
        }
        if !cfg.bind.ip().is_loopback() && cfg.tls.is_none() {
            return Err(ServerError::TlsRequired(cfg.bind));
        }
        let listener = TcpListener::bind(cfg.bind).await.map_err(|e| ServerError::Bind(cfg.bind, e))?;
        let addr = listener.local_addr().map_err(|e| ServerError::Bind(cfg.bind, e))?;
        let stats = Arc::new(ServerStats::default());
        let (stop, stop_rx) = watch::channel(None);
        let turns = Arc::new(Semaphore::new(cfg.render_turns.max(1)));
        let mut cfg = cfg;
        if cfg.name.is_empty() {
            cfg.name = format!("voxwarp@{}:{}", crate::discovery::host_name(), addr.port());
        }
        let name = cfg.name.clone();
        let cfg = Arc::new(cfg);
        let st = stats.clone();
        let task = tokio::spawn(async move {
            let mut stop_rx = stop_rx;
            loop {
                tokio::select! {
                    _ = stop_rx.changed() => break,
                    acc = listener.accept() => match acc {
                        Ok((sock, peer)) => {
                            st.clients_accepted.fetch_add(1, Ordering::Relaxed);
                            let (cfg, catalog, st, stop_rx) = (cfg.clone(), catalog.clone(), st.clone(), stop_rx.clone());
                            let turns = turns.clone();
                            tokio::spawn(async move {
                                let _ = sock.set_nodelay(true);
                                let result = serve_client(sock, &cfg, catalog, &st, turns, stop_rx).await;
                                match result {
                                    Ok(()) => tracing::info!("{peer}: session ended"),
                                    Err(reason) => {
                                        st.clients_dropped.fetch_add(1, Ordering::Relaxed);
                                        tracing::warn!("{peer}: disconnected: {reason}");
                                    }
                                }
                            });
                        }
                        Err(e) => tracing::warn!("accept failed: {e}"),
                    },
                }
            }
        });
        tracing::info!("serving on {addr}");
        Ok(Server { addr, name, stats, stop, task })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// What Welcome, Status and the announcement call this server.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn stats(&self) -> &Arc<ServerStats> {
        &self.stats
    }

    /// Stops accepting and ends every session.
    pub async fn shutdown(self) {
        let _ = self.stop.send(Some(String::new()));
        let _ = self.task.await;
    }

    /// Stops accepting, and tells every client why before its session ends (an MPI job being
    /// stopped). Waits up to a second for the sessions to say it.
    pub async fn shutdown_because(self, reason: &str) {
        let _ = self.stop.send(Some(reason.to_string()));
        let _ = self.task.await;
        let end = Instant::now() + Duration::from_secs(1);
        while self.stats.clients.load(Ordering::Acquire) > 0 && Instant::now() < end {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}

async fn send_error(w: &mut Writer, code: ErrorCode, message: &str) {
    let m = Message::new(Kind::Error, &ErrorMsg::new(code, message), Vec::new());
    let _ = tokio::time::timeout(Duration::from_millis(200), wire::write_message(w, &m)).await;
}

/// Compares digests, not the strings: `ct_eq` on slices returns early when their lengths differ,
/// which would tell a client how long the token is.
fn token_matches(given: &str, token: &str) -> bool {
    use sha2::{Digest, Sha256};
    bool::from(Sha256::digest(given.as_bytes()).ct_eq(&Sha256::digest(token.as_bytes())))
}

/// A session's place among `max_clients`; given back on drop.
struct Seat(Arc<ServerStats>);

impl Seat {
    fn take(stats: &Arc<ServerStats>, max: u32) -> Option<Seat> {
        stats.clients.fetch_update(Ordering::AcqRel, Ordering::Acquire, |c| (c < max).then_some(c + 1)).ok()?;
        Some(Seat(stats.clone()))
    }
}

impl Drop for Seat {
    fn drop(&mut self) {
        self.0.clients.fetch_sub(1, Ordering::AcqRel);
    }
}

fn status(cfg: &ServerConfig, catalog: &dyn Catalog, stats: &ServerStats) -> ServerStatus {
    ServerStatus {
        server: cfg.name.clone(),
        backend: cfg.backend.clone(),
        volumes: catalog.scenes(),
        clients: stats.clients.load(Ordering::Acquire),
        max_clients: cfg.max_clients,
        token: cfg.token.is_some(),
        tls: cfg.tls.is_some(),
    }
}

struct Current {
    scene: String,
    tf: String,
    source: Arc<dyn FrameSource>,
}

/// A rendered pair on its way to the sender.
struct Rendered {
    req: RenderRequest,
    frames: Vec<(Frame25D, f64)>,
    merged: u64,
    /// The time step rendered, for a time-varying source.
    step: Option<u32>,
}

async fn serve_client(
    sock: TcpStream,
    cfg: &ServerConfig,
    catalog: Arc<dyn Catalog>,
    stats: &Arc<ServerStats>,
    turns: Arc<Semaphore>,
    stop: watch::Receiver<Option<String>>,
) -> Result<(), String> {
    let (mut rd, mut wr) = match &cfg.tls {
        None => crate::tls::plain(sock),
        Some(tls) => match tokio::time::timeout(cfg.handshake_timeout, tls.accept(sock)).await {
            Err(_) => return Err("no TLS handshake within the handshake timeout".into()),
            Ok(Err(e)) => return Err(format!("TLS handshake: {e}")),
            Ok(Ok(halves)) => halves,
        },
    };
    // Handshake.
    let first =
        match tokio::time::timeout(cfg.handshake_timeout, wire::read_message_limited(&mut rd, wire::MAX_HELLO)).await {
            Err(_) => return Err("no hello within the handshake timeout".into()),
            Ok(Err(e)) => return Err(format!("bad handshake: {e}")),
            Ok(Ok(m)) => m,
        };
    if first.kind == Kind::Status {
        let m = Message::new(Kind::StatusReply, &status(cfg, catalog.as_ref(), stats), Vec::new());
        let _ = tokio::time::timeout(cfg.write_timeout, wire::write_message(&mut wr, &m)).await;
        return Ok(());
    }
    let hello: Hello = match first.expect(Kind::Hello) {
        Ok(h) => h,
        Err(e) => {
            send_error(&mut wr, ErrorCode::Handshake, &format!("bad handshake: {e}")).await;
            return Err(format!("bad handshake: {e}"));
        }
    };
    if hello.version != wire::VERSION {
        let msg = format!("protocol version {} is not supported (server speaks {})", hello.version, wire::VERSION);
        send_error(&mut wr, ErrorCode::Version, &msg).await;
        return Err(msg);
    }
    if let Some(token) = &cfg.token {
        let given = hello.token.as_deref().unwrap_or("");
        if !token_matches(given, token) {
            send_error(&mut wr, ErrorCode::Token, "wrong or missing token").await;
            return Err("wrong or missing token".into());
        }
    }
    let Some(_seat) = Seat::take(stats, cfg.max_clients) else {
        stats.clients_refused.fetch_add(1, Ordering::Relaxed);
        let msg = format!(
            "server full: {} clients is its --max-clients; try again later, or connect through a manager, which queues",
            cfg.max_clients
        );
        send_error(&mut wr, ErrorCode::Full, &msg).await;
        return Err(msg);
    };
    let (scene, tf) = catalog.default_scene();
    let source = {
        let (c, s, t) = (catalog.clone(), scene.clone(), tf.clone());
        match tokio::task::spawn_blocking(move || c.open(&s, &t)).await.map_err(|e| e.to_string())? {
            Ok(source) => source,
            // The client is told, or it would only see the connection close.
            Err(e) => {
                let msg = format!("cannot open scene {scene}: {e}");
                send_error(&mut wr, ErrorCode::Renderer, &msg).await;
                return Err(msg);
            }
        }
    };
    let welcome =
        Welcome { version: wire::VERSION, server: cfg.name.clone(), scenes: catalog.scenes(), look: catalog.look() };
    wire::write_message(&mut wr, &Message::new(Kind::Welcome, &welcome, Vec::new()))
        .await
        .map_err(|e| e.to_string())?;
    tracing::info!("client '{}' connected, scene {scene}", hello.client);

    let current = Arc::new(Mutex::new(Current { scene, tf, source }));
    let pending = Arc::new(AtomicU64::new(0));
    let jpeg = match cfg.color_codec {
        ColorCodec::Jpeg(q) => Some(q),
        _ => None,
    };
    let rate = Rate {
        control: Arc::new(Mutex::new(RateControl::new(cfg.rate, jpeg, Instant::now()))),
        acked: Arc::new(Notify::new()),
        gate: hello.acks,
    };
    let (req_tx, req_rx) = watch::channel::<Option<RenderRequest>>(None);
    let (out_tx, out_rx) = mpsc::channel::<Result<Rendered, String>>(1);

    let limits = Limits { max_viewport: cfg.max_viewport, idle: cfg.idle_timeout, body: cfg.read_timeout };
    let shared = Shared { current, pending, stats: stats.clone(), rate };
    let mut reader = tokio::spawn(read_loop(rd, limits, catalog, req_tx, shared.clone()));
    let render = tokio::spawn(render_loop(req_rx, out_tx, turns, cfg.slowdown, shared.clone()));
    let mut sender = tokio::spawn(send_loop(wr, out_rx, stop, cfg.clone(), shared));
    let (reader_abort, render_abort, sender_abort) =
        (reader.abort_handle(), render.abort_handle(), sender.abort_handle());
    let flat = |r: Result<Result<(), String>, tokio::task::JoinError>| r.map_err(|e| e.to_string()).and_then(|r| r);
    // A stop reaches the sender, which says goodbye (or why) and ends. The sender also ends,
    // cleanly, when the reader does (the render stage ends with it): then the reader's result
    // says why, and a client cut off for what it sent is not counted as one that left.
    let result = tokio::select! {
        biased;
        r = &mut reader => flat(r),
        r = &mut sender => match flat(r) {
            Ok(()) if reader.is_finished() => flat((&mut reader).await),
            other => other,
        },
    };
    reader_abort.abort();
    render_abort.abort();
    sender_abort.abort();
    result
}

fn validate(req: &RenderRequest, max_viewport: u32) -> Result<(), String> {
    if req.eyes.is_empty() || req.eyes.len() > 2 {
        return Err(format!("a render request needs 1 or 2 eyes, got {}", req.eyes.len()));
    }
    for e in &req.eyes {
        let vp = e.viewport;
        let ok = |v: f64| v.is_finite() && v >= 1.0 && v <= max_viewport as f64 && v.fract() == 0.0;
        if !ok(vp.w) || !ok(vp.h) || !vp.l.is_finite() || !vp.b.is_finite() {
            return Err(format!("viewport {}x{} must be whole and 1..={max_viewport}", vp.w, vp.h));
        }
        let finite = |m: &glam::DMat4| m.to_cols_array().iter().all(|v| v.is_finite());
        if !finite(&e.view) || !finite(&e.proj) || e.proj.determinant() == 0.0 || e.view.determinant() == 0.0 {
            return Err("view and projection must be finite and invertible".into());
        }
    }
    Ok(())
}

/// A session's rate control: the controller, a wake-up for each ack, and whether the client
/// acknowledges pairs (only then does the window hold rendering back; the `max_mbit` pacer and
/// the quality levels apply to every client).
#[derive(Clone)]
struct Rate {
    control: Arc<Mutex<RateControl>>,
    acked: Arc<Notify>,
    gate: bool,
}

impl Rate {
    fn with<T>(&self, f: impl FnOnce(&mut RateControl) -> T) -> Option<T> {
        self.control.lock().ok().map(|mut r| f(&mut r))
    }

    /// Waits until the window has room. Re-checks every 50 ms, since a lost ack sends no
    /// wake-up and expiry opens the window by time.
    async fn room(&self) {
        while self.gate && self.with(|r| r.may_render(Instant::now())) == Some(false) {
            let _ = tokio::time::timeout(Duration::from_millis(50), self.acked.notified()).await;
        }
    }
}

fn take_acks(acked: &[u64], rate: &Rate, stats: &ServerStats) -> Result<(), String> {
    if acked.len() > wire::MAX_ACKS {
        return Err(format!("{} acks in one message, more than {}", acked.len(), wire::MAX_ACKS));
    }
    let now = Instant::now();
    let known = acked.iter().filter(|&&ts| rate.with(|r| r.on_ack(ts, now)) == Some(true)).count();
    if known > 0 {
        stats.pairs_acked.fetch_add(known as u64, Ordering::Relaxed);
        rate.acked.notify_one();
    }
    Ok(())
}

#[derive(Clone, Copy)]
struct Limits {
    max_viewport: u32,
    idle: Duration,
    body: Duration,
}

/// What a session's reader, render stage and sender share.
#[derive(Clone)]
struct Shared {
    current: Arc<Mutex<Current>>,
    /// Requests received since the render stage last took one (for the merge count).
    pending: Arc<AtomicU64>,
    stats: Arc<ServerStats>,
    rate: Rate,
}

async fn read_loop(
    mut rd: Reader,
    limits: Limits,
    catalog: Arc<dyn Catalog>,
    req_tx: watch::Sender<Option<RenderRequest>>,
    sh: Shared,
) -> Result<(), String> {
    let Shared { current, pending, stats, rate } = sh;
    loop {
        let m = match wire::read_message_timed(&mut rd, wire::MAX_CLIENT_MESSAGE, limits.idle, limits.body).await {
            Ok(m) => m,
            Err(WireError::Closed) => return Ok(()),
            Err(e) => return Err(e.to_string()),
        };
        match m.kind {
            Kind::RenderRequest => {
                let req: RenderRequest = m.decode().map_err(|e| e.to_string())?;
                validate(&req, limits.max_viewport)?;
                take_acks(&req.acked, &rate, &stats)?;
                // The merging of thesis Fig. 6.7: a newer request replaces one not yet taken.
                pending.fetch_add(1, Ordering::Relaxed);
                req_tx.send_replace(Some(req));
            }
            Kind::SelectScene | Kind::SetTransferFunction => {
                let (scene, tf) = {
                    let c = current.lock().map_err(|_| "poisoned")?;
                    (c.scene.clone(), c.tf.clone())
                };
                let (scene, tf) = if m.kind == Kind::SelectScene {
                    (m.decode::<SelectScene>().map_err(|e| e.to_string())?.scene, tf)
                } else {
                    (scene, m.decode::<SetTransferFunction>().map_err(|e| e.to_string())?.tf)
                };
                let c = catalog.clone();
                let (s2, t2) = (scene.clone(), tf.clone());
                match tokio::task::spawn_blocking(move || c.open(&s2, &t2)).await.map_err(|e| e.to_string())? {
                    Ok(source) => {
                        *current.lock().map_err(|_| "poisoned")? = Current { scene, tf, source };
                    }
                    // A scene the server does not offer is the client's mistake, not a protocol
                    // violation: say so and keep the session.
                    Err(e) => tracing::info!("refused scene change: {e}"),
                }
            }
            Kind::Ack => {
                let ack: Ack = m.decode().map_err(|e| e.to_string())?;
                take_acks(&ack.acked, &rate, &stats)?;
            }
            Kind::Bye => return Ok(()),
            other => return Err(format!("unexpected {other:?} from a client")),
        }
    }
}

async fn render_loop(
    mut req_rx: watch::Receiver<Option<RenderRequest>>,
    out_tx: mpsc::Sender<Result<Rendered, String>>,
    turns: Arc<Semaphore>,
    slowdown: f64,
    sh: Shared,
) {
    let Shared { current, pending, stats, rate } = sh;
    while req_rx.changed().await.is_ok() {
        // Wait for room on the link, then for this session's turn, so the request rendered is
        // the newest one when both come.
        rate.room().await;
        let Ok(turn) = turns.clone().acquire_owned().await else { return };
        let scale = rate.with(|r| r.level().scale).unwrap_or(1.0);
        let Some(req) = req_rx.borrow_and_update().clone() else { continue };
        let merged = pending.swap(0, Ordering::Relaxed).saturating_sub(1);
        stats.requests_merged.fetch_add(merged, Ordering::Relaxed);
        let Ok(source) = current.lock().map(|c| c.source.clone()) else { return };
        let start = Instant::now();
        let r = req.clone();
        // Both eyes render one step: a time-varying source never mixes steps within a pair.
        let steps = source.steps().max(1);
        let step = (steps > 1).then(|| (req.step.unwrap_or(0) % u64::from(steps)) as u32);
        let frames = tokio::task::spawn_blocking(move || {
            r.eyes
                .iter()
                .map(|e| {
                    let t = Instant::now();
                    let cam = Camera { view: e.view, proj: e.proj, viewport: e.viewport.scaled(scale) };
                    let mut f = source.render_step(step.unwrap_or(0), &cam, r.heuristic, r.lighting)?;
                    f.eye = e.eye;
                    f.timestamp_ns = r.timestamp_ns;
                    Ok((f, t.elapsed().as_secs_f64() * 1e3))
                })
                .collect::<Result<Vec<_>, String>>()
        })
        .await;
        drop(turn);
        let frames = match frames {
            Ok(Ok(f)) => f,
            // The request is dropped, the client keeps its last pair and asks again; unless the
            // source can render nothing more, when the session ends with its reason.
            Ok(Err(e)) => {
                tracing::error!("rendering timestamp {} failed: {e}", req.timestamp_ns);
                let Ok(source) = current.lock().map(|c| c.source.clone()) else { return };
                if let Some(why) = source.failed() {
                    let _ = out_tx.send(Err(why)).await;
                    return;
                }
                continue;
            }
            Err(_) => return,
        };
        if slowdown > 0.0 {
            tokio::time::sleep(start.elapsed().mul_f64(slowdown.min(100.0))).await;
        }
        stats.span(Span { stage: Stage::Render, timestamp_ns: req.timestamp_ns, start, end: Instant::now() });
        stats.frames_rendered.fetch_add(1, Ordering::Relaxed);
        if out_tx.send(Ok(Rendered { req, frames, merged, step })).await.is_err() {
            return;
        }
    }
}

/// Compresses and sends; the render stage meanwhile renders the next pair.
async fn send_loop(
    mut wr: Writer,
    mut out_rx: mpsc::Receiver<Result<Rendered, String>>,
    mut stop: watch::Receiver<Option<String>>,
    cfg: ServerConfig,
    sh: Shared,
) -> Result<(), String> {
    let Shared { stats, rate, .. } = sh;
    loop {
        let r = tokio::select! {
            r = out_rx.recv() => match r {
                None => return Ok(()),
                Some(Ok(r)) => r,
                Some(Err(why)) => {
                    let msg = format!("the renderer failed: {why}");
                    send_error(&mut wr, ErrorCode::Renderer, &msg).await;
                    return Err(msg);
                }
            },
            _ = stop.changed() => {
                let why = stop.borrow().clone().unwrap_or_default();
                if !why.is_empty() {
                    send_error(&mut wr, ErrorCode::Renderer, &why).await;
                }
                return Ok(());
            }
        };
        let start = Instant::now();
        let cc = match (cfg.color_codec, rate.with(|r| r.level().quality)) {
            (ColorCodec::Jpeg(_), Some(Some(q))) => ColorCodec::Jpeg(q),
            // Only `auto`'s ladder has a lossless level above its JPEG ones.
            (ColorCodec::Jpeg(_), Some(None)) => ColorCodec::Snappy,
            (c, _) => c,
        };
        let dc = cfg.depth_codec;
        let msg = tokio::task::spawn_blocking(move || encode_pair(r, cc, dc)).await.map_err(|e| e.to_string())?;
        let ts = r_timestamp(&msg);
        let bytes = msg.header.len() + msg.blobs.len();
        let wait = rate.with(|r| r.pace(bytes, Instant::now())).unwrap_or_default();
        if !wait.is_zero() {
            tokio::time::sleep(wait).await;
        }
        match tokio::time::timeout(cfg.write_timeout, wire::write_message(&mut wr, &msg)).await {
            Err(_) => return Err(format!("slow reader: a frame pair took over {:?} to send", cfg.write_timeout)),
            Ok(Err(e)) => return Err(e.to_string()),
            Ok(Ok(())) => {}
        }
        let now = Instant::now();
        let snap = rate.with(|r| {
            r.on_sent(ts, bytes, now);
            r.snapshot(now)
        });
        if let Ok(mut s) = stats.rate.lock() {
            *s = snap;
        }
        stats.span(Span { stage: Stage::Send, timestamp_ns: ts, start, end: now });
        stats.frames_sent.fetch_add(1, Ordering::Relaxed);
    }
}

fn r_timestamp(m: &Message) -> u64 {
    m.decode::<FramePairHeader>().map(|h| h.timestamp_ns).unwrap_or(0)
}

fn encode_pair(r: Rendered, cc: ColorCodec, dc: DepthCodec) -> Message {
    encode_frame_pair_at(&r.req, r.merged, &r.frames, cc, dc, r.step)
}

/// The FramePair message answering `req`: header, then per eye the color and depth blobs.
/// `frames` holds each eye's frame and its render time (ms).
pub fn encode_frame_pair(
    req: &RenderRequest,
    merged: u64,
    frames: &[(Frame25D, f64)],
    cc: ColorCodec,
    dc: DepthCodec,
) -> Message {
    encode_frame_pair_at(req, merged, frames, cc, dc, None)
}

/// [`encode_frame_pair`] for time step `step` of a time-varying source.
pub fn encode_frame_pair_at(
    req: &RenderRequest,
    merged: u64,
    frames: &[(Frame25D, f64)],
    cc: ColorCodec,
    dc: DepthCodec,
    step: Option<u32>,
) -> Message {
    let mut blobs = Vec::new();
    let mut eyes = Vec::new();
    for (f, render_ms) in frames {
        let t = Instant::now();
        let crop = crate::crop::choose(f);
        let mut layer_blobs = Vec::new();
        let mut layer_bytes = Vec::new();
        for l in &f.layers {
            let (c, front, back, w, h) = match crop {
                None => (std::borrow::Cow::Borrowed(&l.color[..]), l.front.clone(), l.back.clone(), f.width, f.height),
                Some(r) => {
                    let (c, front, back) = crate::crop::cut_layer(l, f.width, r);
                    (std::borrow::Cow::Owned(c), front, back, r.w, r.h)
                }
            };
            let (c, front, back) = (
                codec::encode_color(&c, w, h, cc),
                codec::encode_depth(&front, w.max(1), dc),
                codec::encode_depth(&back, w.max(1), dc),
            );
            layer_blobs.push(crate::wire::LayerBlobs {
                color_len: c.len() as u32,
                front_len: front.len() as u32,
                back_len: back.len() as u32,
            });
            layer_bytes.extend([c, front, back].concat());
        }
        let (color, depth, normals) = match crop {
            None => (
                codec::encode_color(&f.color, f.width, f.height, cc),
                codec::encode_depth(&f.depth, f.width, dc),
                f.normals.as_ref().map(|n| codec::encode_normals(&n.oct)).unwrap_or_default(),
            ),
            Some(r) => {
                let (c, d, n) = crate::crop::cut(f, r);
                (
                    codec::encode_color(&c, r.w, r.h, cc),
                    codec::encode_depth(&d, r.w.max(1), dc),
                    n.map(|n| codec::encode_normals(&n)).unwrap_or_default(),
                )
            }
        };
        eyes.push(EyeFrameHeader {
            eye: f.eye,
            width: f.width,
            height: f.height,
            depth_range: f.depth_range,
            precision: f.depth.precision(),
            view: f.view,
            proj: f.proj,
            viewport: f.viewport,
            color_codec: cc,
            color_len: color.len() as u32,
            depth_codec: dc,
            depth_len: depth.len() as u32,
            normal_len: normals.len() as u32,
            shading: f.normals.as_ref().map(|n| n.shading),
            crop,
            layers: layer_blobs,
            why: f.why.clone(),
            render_ms: *render_ms,
            compress_ms: t.elapsed().as_secs_f64() * 1e3,
        });
        blobs.extend_from_slice(&color);
        blobs.extend_from_slice(&depth);
        blobs.extend_from_slice(&normals);
        blobs.extend_from_slice(&layer_bytes);
    }
    Message::new(
        Kind::FramePair,
        &FramePairHeader { timestamp_ns: req.timestamp_ns, request: req.request, merged, eyes, step },
        blobs,
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn tokens_match_only_when_equal_whatever_their_lengths() {
        assert!(super::token_matches("s3cret", "s3cret"));
        for wrong in ["", "s3cre", "s3cret!", "S3cret", &"s".repeat(4000)] {
            assert!(!super::token_matches(wrong, "s3cret"), "{wrong:?}");
        }
    }
}
