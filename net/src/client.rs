//! The display client's network side (thesis 6.2.1): a background task sends the newest pose —
//! updates it could not send yet are merged — and another receives 2.5D frame pairs into a
//! [`FrameSlot`]. The display reads the slot and never waits. When the server goes away the
//! client reconnects with backoff while the display keeps reprojecting the last pair.

use crate::codec::{self, CodecError};
use crate::link::{self, LinkParams};
use crate::slot::{FramePair, FrameSlot};
use crate::wire::{
    self, AssignRequest, Assigned, ErrorMsg, FramePairHeader, Hello, Kind, Lost, Message, Queued, RenderRequest,
    SelectScene, SetTransferFunction, Welcome,
};
use reprojection::camera::ContentRect;
use reprojection::Frame25D;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::net::TcpStream;
use tokio::sync::watch;

/// Where sessions come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Endpoint {
    Server(SocketAddr),
    /// A [`crate::manager`], asked for a server offering the scene (and backend) before every
    /// session.
    Manager {
        addr: SocketAddr,
        backend: Option<String>,
    },
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::Server(a) => write!(f, "{a}"),
            Endpoint::Manager { addr, .. } => write!(f, "manager {addr}"),
        }
    }
}

#[derive(Clone, Debug)]
pub struct ClientConfig {
    pub endpoint: Endpoint,
    pub token: Option<String>,
    pub name: String,
    /// Simulated link towards the server (requests).
    pub uplink: LinkParams,
    /// Simulated link from the server (frames).
    pub downlink: LinkParams,
    pub scene: Option<String>,
    pub tf: Option<String>,
    /// Sessions over TLS, verifying the server as `host` (the name or IP its certificate has;
    /// empty: the IP of the address connected to).
    pub tls: Option<(crate::tls::TlsClient, String)>,
    pub backoff_min: Duration,
    pub backoff_max: Duration,
    /// Seed of the simulated links' jitter (uplink; the downlink uses seed + 1), so two
    /// clients of one display can jitter independently.
    pub link_seed: u64,
    /// Acknowledge each pair on arrival, so the server renders only what the link delivers
    /// (`net::rate`); off for comparison.
    pub acks: bool,
}

impl ClientConfig {
    pub fn new(addr: SocketAddr) -> Self {
        Self::to(Endpoint::Server(addr))
    }

    pub fn to(endpoint: Endpoint) -> Self {
        Self {
            endpoint,
            token: None,
            name: "voxwarp-client".into(),
            uplink: LinkParams::NONE,
            downlink: LinkParams::NONE,
            scene: None,
            tf: None,
            tls: None,
            backoff_min: Duration::from_millis(50),
            backoff_max: Duration::from_secs(2),
            link_seed: 1,
            acks: true,
        }
    }
}

#[derive(Default)]
pub struct ClientStats {
    pub connected: AtomicBool,
    pub connects: AtomicU64,
    pub requests_sent: AtomicU64,
    pub pairs_received: AtomicU64,
    pub bytes_received: AtomicU64,
    /// Bytes of the pairs that came out of the (simulated) link: what it delivered.
    pub bytes_arrived: AtomicU64,
    /// Pairs refused at decode (no eyes, wrong sizes, a repeated timestamp, bad blobs).
    pub pairs_refused: AtomicU64,
    /// Why the last pair was refused.
    pub last_refusal: Mutex<Option<String>>,
    /// Scenes the server offered in its last Welcome.
    pub scenes: Mutex<Vec<String>>,
    /// How that server renders, as its last Welcome said (`None`: it did not say).
    pub look: Mutex<Option<reprojection::Look>>,
    pub last_error: Mutex<Option<String>>,
    /// Through a manager: the place in its queue (0 when not waiting), and how often a server
    /// was assigned, or lost while in use.
    pub queue_position: AtomicU32,
    pub assignments: AtomicU64,
    pub servers_lost: AtomicU64,
    /// The server of the current session.
    pub server: Mutex<Option<SocketAddr>>,
    /// Why the last session ended or never began (with `last_error`'s text).
    pub failure: Mutex<Option<Failure>>,
}

pub struct Client {
    pose: watch::Sender<Option<RenderRequest>>,
    tf: watch::Sender<Option<String>>,
    links: Links,
    slot: Arc<FrameSlot>,
    stats: Arc<ClientStats>,
    task: tokio::task::JoinHandle<()>,
    epoch: Instant,
}

impl Drop for Client {
    fn drop(&mut self) {
        self.task.abort();
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{0}")]
    Wire(#[from] wire::WireError),
    #[error("{0}")]
    Codec(#[from] CodecError),
    #[error("server said: {0}")]
    Server(String),
    #[error("server said: {}", .0.message)]
    Refused(ErrorMsg),
    #[error("frame pair blobs are {got} bytes, the header announces {want}")]
    BlobSize { want: usize, got: usize },
    #[error("connect: {0}")]
    Connect(std::io::Error),
    #[error("TLS: {0}")]
    Tls(String),
    #[error("connect to the manager: {0}")]
    Manager(std::io::Error),
    #[error("the manager says server {server} is gone: {reason}")]
    Lost { server: String, reason: String },
    #[error("frame of {0}x{1} is larger than any viewport")]
    FrameSize(u32, u32),
    #[error("a frame pair needs 1 or 2 eyes, this one has {0}")]
    EyeCount(usize),
    #[error("eye {eye} is {width}x{height}, its viewport {vw}x{vh}")]
    EyeSize { eye: usize, width: u32, height: u32, vw: f64, vh: f64 },
    #[error("the two eyes of a pair must differ, both are {0:?}")]
    SameEye(reprojection::Eye),
    #[error("timestamp {got} repeats or precedes the newest pair's ({newest})")]
    Timestamp { got: u64, newest: u64 },
    #[error("a view or projection is not finite and invertible")]
    Matrix,
    #[error("eye {0}: a normal buffer needs a shading model, and a shading model a normal buffer")]
    Normals(usize),
    #[error("eye {eye}: the rectangle {rect:?} is outside its {width}x{height} frame")]
    Crop { eye: usize, rect: crate::crop::Rect, width: u32, height: u32 },
    #[error("eye {eye}: {error}")]
    Layers { eye: usize, error: reprojection::LayerError },
}

/// Why a client has no session, in terms a user can act on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Failure {
    /// The server refused the token (wrong or missing `--token`).
    WrongToken,
    /// Nothing listens at the address.
    Refused,
    /// No answer from the address (down, filtered, or no route).
    Unreachable,
    /// The server is at its `--max-clients`, or the manager's queue is full.
    Full,
    /// Waiting in a manager's queue.
    Queued,
    /// The server speaks another protocol version.
    Version,
    /// The TLS handshake failed: an untrusted or mismatched certificate, or no TLS there.
    Tls,
    Other,
}

impl SessionError {
    pub fn failure(&self) -> Failure {
        use std::io::ErrorKind as K;
        match self {
            SessionError::Connect(e) | SessionError::Manager(e) => match e.kind() {
                K::ConnectionRefused => Failure::Refused,
                K::TimedOut | K::HostUnreachable | K::NetworkUnreachable | K::AddrNotAvailable => Failure::Unreachable,
                _ => Failure::Other,
            },
            SessionError::Tls(_) => Failure::Tls,
            SessionError::Refused(m) => match m.code {
                wire::ErrorCode::Token => Failure::WrongToken,
                wire::ErrorCode::Full => Failure::Full,
                wire::ErrorCode::Version => Failure::Version,
                _ => Failure::Other,
            },
            _ => Failure::Other,
        }
    }
}

impl Client {
    /// Starts the background tasks on the current tokio runtime.
    pub fn spawn(cfg: ClientConfig) -> Client {
        let (pose, pose_rx) = watch::channel(None);
        let (tf, tf_rx) = watch::channel(cfg.tf.clone());
        let links = Links { up: Arc::new(Mutex::new(cfg.uplink)), down: Arc::new(Mutex::new(cfg.downlink)) };
        let slot = FrameSlot::new();
        let stats = Arc::new(ClientStats::default());
        let epoch = Instant::now();
        let task = tokio::spawn(run(cfg, pose_rx, tf_rx, links.clone(), slot.clone(), stats.clone(), epoch));
        Client { pose, tf, links, slot, stats, task, epoch }
    }

    /// Queues the newest pose; one not yet sent is replaced (merged). Never blocks.
    pub fn request(&self, req: RenderRequest) {
        self.pose.send_replace(Some(req));
    }

    pub fn slot(&self) -> &Arc<FrameSlot> {
        &self.slot
    }

    pub fn stats(&self) -> &Arc<ClientStats> {
        &self.stats
    }

    /// Asks the server for another transfer function (a preset name), now and after reconnects.
    pub fn set_transfer_function(&self, tf: &str) {
        self.tf.send_replace(Some(tf.to_string()));
    }

    /// Changes the simulated links; messages sent from now on see the new parameters.
    pub fn set_links(&self, up: LinkParams, down: LinkParams) {
        if let Ok(mut p) = self.links.up.lock() {
            *p = up;
        }
        if let Ok(mut p) = self.links.down.lock() {
            *p = down;
        }
    }

    /// Nanoseconds since the client started: the clock of timestamps and `received_ns`.
    pub fn now_ns(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }
}

/// The simulated links' parameters, shared with every session's links.
#[derive(Clone)]
struct Links {
    up: Arc<Mutex<LinkParams>>,
    down: Arc<Mutex<LinkParams>>,
}

async fn run(
    cfg: ClientConfig,
    mut pose: watch::Receiver<Option<RenderRequest>>,
    mut tf: watch::Receiver<Option<String>>,
    links: Links,
    slot: Arc<FrameSlot>,
    stats: Arc<ClientStats>,
    epoch: Instant,
) {
    let mut backoff = cfg.backoff_min;
    loop {
        let started = Instant::now();
        let result = match &cfg.endpoint {
            Endpoint::Server(addr) => session(*addr, &cfg, &mut pose, &mut tf, &links, &slot, &stats, epoch).await,
            Endpoint::Manager { addr, backend } => {
                managed(*addr, backend, &cfg, &mut pose, &mut tf, &links, &slot, &stats, epoch).await
            }
        };
        stats.connected.store(false, Ordering::Relaxed);
        if let Ok(mut s) = stats.server.lock() {
            *s = None;
        }
        if let Err(e) = &result {
            tracing::debug!("session with {} ended: {e}", cfg.endpoint);
            if let Ok(mut f) = stats.failure.lock() {
                *f = Some(e.failure());
            }
            if let Ok(mut l) = stats.last_error.lock() {
                *l = Some(e.to_string());
            }
        }
        // A session that ran a while resets the backoff; quick failures double it.
        backoff = if started.elapsed() > Duration::from_secs(2) {
            cfg.backoff_min
        } else {
            (backoff * 2).min(cfg.backoff_max)
        };
        tokio::time::sleep(backoff).await;
    }
}

/// A TCP connection within 2 s, without Nagle's delay; `err` says to what.
async fn connect(addr: SocketAddr, err: fn(std::io::Error) -> SessionError) -> Result<TcpStream, SessionError> {
    let sock = tokio::time::timeout(Duration::from_secs(2), TcpStream::connect(addr))
        .await
        .map_err(|_| err(std::io::ErrorKind::TimedOut.into()))?
        .map_err(err)?;
    let _ = sock.set_nodelay(true);
    Ok(sock)
}

/// A session with the server a manager assigns; the manager connection stays open while it
/// lasts, which holds the server.
#[allow(clippy::too_many_arguments)]
async fn managed(
    manager: SocketAddr,
    backend: &Option<String>,
    cfg: &ClientConfig,
    pose: &mut watch::Receiver<Option<RenderRequest>>,
    tf: &mut watch::Receiver<Option<String>>,
    links: &Links,
    slot: &Arc<FrameSlot>,
    stats: &Arc<ClientStats>,
    epoch: Instant,
) -> Result<(), SessionError> {
    let sock = connect(manager, SessionError::Manager).await?;
    let (mut rd, mut wr) = sock.into_split();
    let ask = AssignRequest { client: cfg.name.clone(), volume: cfg.scene.clone(), backend: backend.clone() };
    wire::write_message(&mut wr, &Message::new(Kind::Assign, &ask, Vec::new())).await?;
    let assigned = loop {
        let m = wire::read_message(&mut rd).await?;
        match m.kind {
            Kind::Queued => {
                let q: Queued = m.decode()?;
                tracing::info!("waiting for a server, place {}: {}", q.position, q.reason);
                stats.queue_position.store(q.position, Ordering::Relaxed);
                if let Ok(mut l) = stats.last_error.lock() {
                    *l = Some(format!("queued at place {}: {}", q.position, q.reason));
                }
                if let Ok(mut f) = stats.failure.lock() {
                    *f = Some(Failure::Queued);
                }
            }
            Kind::Assigned => break m.decode::<Assigned>()?,
            Kind::Error => return Err(SessionError::Refused(m.decode::<ErrorMsg>()?)),
            other => return Err(SessionError::Server(format!("unexpected {other:?} from the manager"))),
        }
    };
    stats.queue_position.store(0, Ordering::Relaxed);
    stats.assignments.fetch_add(1, Ordering::Relaxed);
    tracing::info!("the manager assigned {} at {}", assigned.server, assigned.addr);
    let lost = async {
        match wire::read_message(&mut rd).await {
            Ok(m) if m.kind == Kind::Lost => {
                let l: Lost = m.decode()?;
                stats.servers_lost.fetch_add(1, Ordering::Relaxed);
                Err(SessionError::Lost { server: l.server, reason: l.reason })
            }
            Ok(m) => Err(SessionError::Server(format!("unexpected {:?} from the manager", m.kind))),
            // The server is fine: a manager that goes away does not end the session.
            Err(e) => {
                tracing::warn!("lost the manager at {manager} ({e}); the session with {} goes on", assigned.addr);
                std::future::pending().await
            }
        }
    };
    let r = tokio::select! {
        r = session(assigned.addr, cfg, pose, tf, links, slot, stats, epoch) => r,
        r = lost => r,
    };
    let _ = tokio::time::timeout(
        Duration::from_millis(200),
        wire::write_message(&mut wr, &Message::new(Kind::Bye, &(), Vec::new())),
    )
    .await;
    r
}

/// How long an ack may wait for a request to carry it before it goes alone.
const ACK_DELAY: Duration = Duration::from_millis(50);

/// Pairs arrived and not yet acknowledged, oldest first (at most `wire::MAX_ACKS`: older ones
/// count as lost on the server, which is what they are to its window by then).
#[derive(Default)]
struct Acks(std::sync::Mutex<(Vec<u64>, Option<Instant>)>);

impl Acks {
    fn push(&self, ts: u64) {
        if let Ok(mut a) = self.0.lock() {
            if a.0.len() == wire::MAX_ACKS {
                a.0.remove(0);
            }
            a.0.push(ts);
            a.1.get_or_insert_with(Instant::now);
        }
    }

    fn take(&self) -> Vec<u64> {
        self.0
            .lock()
            .map(|mut a| {
                a.1 = None;
                std::mem::take(&mut a.0)
            })
            .unwrap_or_default()
    }

    /// The acks, when the oldest has waited `ACK_DELAY`.
    fn take_stale(&self) -> Option<Vec<u64>> {
        let stale = self.0.lock().ok()?.1.is_some_and(|t| t.elapsed() >= ACK_DELAY);
        stale.then(|| self.take())
    }
}

#[allow(clippy::too_many_arguments)]
async fn session(
    addr: SocketAddr,
    cfg: &ClientConfig,
    pose: &mut watch::Receiver<Option<RenderRequest>>,
    tf: &mut watch::Receiver<Option<String>>,
    links: &Links,
    slot: &Arc<FrameSlot>,
    stats: &Arc<ClientStats>,
    epoch: Instant,
) -> Result<(), SessionError> {
    let sock = connect(addr, SessionError::Connect).await?;
    let (mut rd, mut wr) = match &cfg.tls {
        None => crate::tls::plain(sock),
        Some((tls, host)) => {
            let host = if host.is_empty() { addr.ip().to_string() } else { host.clone() };
            tokio::time::timeout(Duration::from_secs(5), tls.connect(sock, &host))
                .await
                .map_err(|_| SessionError::Tls("no TLS handshake within 5 s".into()))?
                .map_err(|e| SessionError::Tls(e.to_string()))?
        }
    };
    let hello = Hello { version: wire::VERSION, client: cfg.name.clone(), token: cfg.token.clone(), acks: cfg.acks };
    wire::write_message(&mut wr, &Message::new(Kind::Hello, &hello, Vec::new())).await?;
    let reply = tokio::time::timeout(Duration::from_secs(5), wire::read_message(&mut rd))
        .await
        .map_err(|_| SessionError::Server("no welcome".into()))??;
    if reply.kind == Kind::Error {
        return Err(SessionError::Refused(reply.decode::<ErrorMsg>()?));
    }
    let welcome: Welcome = reply.expect(Kind::Welcome)?;
    if let Some(Err(e)) = welcome.look.as_ref().map(reprojection::Look::check) {
        return Err(SessionError::Server(format!("its Welcome says it renders at {e}")));
    }
    if let Ok(mut s) = stats.scenes.lock() {
        *s = welcome.scenes;
    }
    if let Ok(mut l) = stats.look.lock() {
        *l = welcome.look;
    }
    if let Some(scene) = &cfg.scene {
        wire::write_message(
            &mut wr,
            &Message::new(Kind::SelectScene, &SelectScene { scene: scene.clone() }, Vec::new()),
        )
        .await?;
    }
    stats.connected.store(true, Ordering::Relaxed);
    stats.connects.fetch_add(1, Ordering::Relaxed);
    if let Ok(mut s) = stats.server.lock() {
        *s = Some(addr);
    }
    // After a reconnect, resend the transfer function and the newest pose at once.
    pose.mark_changed();
    tf.mark_changed();

    // Room for what a real link holds in flight (latency × rate); smaller queues would hold
    // frames back in TCP buffers instead and make them arrive stale.
    let (up_tx, mut up_rx) = link::link_shared::<Message>(links.up.clone(), 256, cfg.link_seed);
    let (down_tx, mut down_rx) = link::link_shared::<Message>(links.down.clone(), 32, cfg.link_seed.wrapping_add(1));
    // No frame pair may be larger than the largest this session asked for could encode to.
    let pair_cap = AtomicU64::new(0);
    let acks = Acks::default();
    let sender = async {
        let mut ack_tick = tokio::time::interval(ACK_DELAY);
        loop {
            let m = tokio::select! {
                r = pose.changed() => {
                    if r.is_err() { break }
                    let Some(mut req) = pose.borrow_and_update().clone() else { continue };
                    pair_cap.fetch_max(largest_pair(&req) as u64, Ordering::Relaxed);
                    req.acked = acks.take();
                    Message::new(Kind::RenderRequest, &req, Vec::new())
                }
                // Acks no request took for a while go alone (a display that stopped asking).
                _ = ack_tick.tick() => {
                    let Some(acked) = acks.take_stale() else { continue };
                    Message::new(Kind::Ack, &wire::Ack { acked }, Vec::new())
                }
                r = tf.changed() => {
                    if r.is_err() { break }
                    let Some(t) = tf.borrow_and_update().clone() else { continue };
                    Message::new(Kind::SetTransferFunction, &SetTransferFunction { tf: t }, Vec::new())
                }
            };
            let n = m.header.len();
            if up_tx.send(m, n).await.is_err() {
                break;
            }
        }
        Ok::<(), SessionError>(())
    };
    let writer = async {
        while let Some(m) = up_rx.recv().await {
            wire::write_message(&mut wr, &m).await?;
            if m.kind == Kind::RenderRequest {
                stats.requests_sent.fetch_add(1, Ordering::Relaxed);
            }
        }
        Ok::<(), SessionError>(())
    };
    let reader = async {
        loop {
            let cap = (pair_cap.load(Ordering::Relaxed) as usize).max(PAIR_SLACK);
            let m = wire::read_message_limited(&mut rd, cap).await?;
            match m.kind {
                Kind::FramePair => {
                    let n = m.header.len() + m.blobs.len();
                    stats.bytes_received.fetch_add(n as u64, Ordering::Relaxed);
                    if down_tx.send(m, n).await.is_err() {
                        return Ok(());
                    }
                }
                Kind::Error => return Err(SessionError::Refused(m.decode::<ErrorMsg>()?)),
                Kind::Bye => return Ok(()),
                other => return Err(SessionError::Server(format!("unexpected {other:?}"))),
            }
        }
    };
    let decoder = async {
        while let Some(m) = down_rx.recv().await {
            stats.bytes_arrived.fetch_add((m.header.len() + m.blobs.len()) as u64, Ordering::Relaxed);
            // Arrived: noted before decoding, so the server's round trip is the link's.
            if let Some(h) = m.decode::<wire::FramePairHeader>().ok().filter(|_| cfg.acks) {
                acks.push(h.timestamp_ns);
            }
            let newest = slot.latest().map(|p| p.timestamp_ns);
            let decoded = tokio::task::spawn_blocking(move || {
                let pair = decode_pair(&m)?;
                match newest {
                    Some(n) if pair.timestamp_ns <= n => {
                        Err(SessionError::Timestamp { got: pair.timestamp_ns, newest: n })
                    }
                    _ => Ok(pair),
                }
            })
            .await
            .map_err(|e| SessionError::Server(e.to_string()))?;
            match decoded {
                Ok(pair) => {
                    stats.pairs_received.fetch_add(1, Ordering::Relaxed);
                    slot.store(FramePair { received_ns: epoch.elapsed().as_nanos() as u64, ..pair });
                }
                // A bad pair is refused alone: the display keeps the last good one, and the
                // session goes on (framing errors, which lose sync, end it in the reader).
                Err(e) => {
                    tracing::warn!("{addr}: refused a frame pair: {e}");
                    stats.pairs_refused.fetch_add(1, Ordering::Relaxed);
                    if let Ok(mut l) = stats.last_refusal.lock() {
                        *l = Some(e.to_string());
                    }
                }
            }
        }
        Ok::<(), SessionError>(())
    };
    tokio::select! {
        r = sender => r,
        r = writer => r,
        r = reader => r,
        r = decoder => r,
    }
}

/// Room for a pair's JSON header and the codecs' worst-case growth.
const PAIR_SLACK: usize = 1 << 20;

/// The largest FramePair that answers `req`: per pixel at most 4 bytes of color, 2 of depth and
/// 4 of normals, and per layer 4 of color and 2 + 2 of depth, each grown by snap's worst case
/// (n + n/6 + 32), under `PAIR_SLACK` for the rest.
fn largest_pair(req: &RenderRequest) -> usize {
    let px: f64 = req.eyes.iter().map(|e| e.viewport.w.max(0.0) * e.viewport.h.max(0.0)).sum();
    (px.min(1e9) as usize) * (12 + 10 * reprojection::MAX_LAYERS) + PAIR_SLACK
}

/// Decodes a FramePair message into frames.
pub fn decode_pair(m: &Message) -> Result<FramePair, SessionError> {
    let h: FramePairHeader = m.expect(Kind::FramePair)?;
    if !(1..=2).contains(&h.eyes.len()) {
        return Err(SessionError::EyeCount(h.eyes.len()));
    }
    if h.eyes.len() == 2 && h.eyes[0].eye == h.eyes[1].eye {
        return Err(SessionError::SameEye(h.eyes[0].eye));
    }
    for (k, e) in h.eyes.iter().enumerate() {
        if e.width == 0 || e.height == 0 || e.width > 16384 || e.height > 16384 {
            return Err(SessionError::FrameSize(e.width, e.height));
        }
        if e.viewport.w != e.width as f64 || e.viewport.h != e.height as f64 {
            return Err(SessionError::EyeSize {
                eye: k,
                width: e.width,
                height: e.height,
                vw: e.viewport.w,
                vh: e.viewport.h,
            });
        }
        let ok = |m: &glam::DMat4| m.is_finite() && m.determinant() != 0.0;
        if !ok(&e.view) || !ok(&e.proj) {
            return Err(SessionError::Matrix);
        }
        if (e.normal_len > 0) != e.shading.is_some() {
            return Err(SessionError::Normals(k));
        }
        if let Some(r) = e.crop {
            if !r.inside(e.width, e.height) {
                return Err(SessionError::Crop { eye: k, rect: r, width: e.width, height: e.height });
            }
        }
        // Before any layer is decoded: a forged count allocates nothing.
        if e.layers.len() > reprojection::MAX_LAYERS {
            return Err(SessionError::Layers { eye: k, error: reprojection::LayerError::TooMany(e.layers.len()) });
        }
    }
    let want: usize = h
        .eyes
        .iter()
        .map(|e| {
            e.color_len as usize
                + e.depth_len as usize
                + e.normal_len as usize
                + e.layers.iter().map(|l| l.len()).sum::<usize>()
        })
        .sum();
    if want != m.blobs.len() {
        return Err(SessionError::BlobSize { want, got: m.blobs.len() });
    }
    let mut at = 0;
    let (mut eyes, mut render_ms, mut compress_ms, mut content) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for e in &h.eyes {
        let color = &m.blobs[at..at + e.color_len as usize];
        at += e.color_len as usize;
        let depth = &m.blobs[at..at + e.depth_len as usize];
        at += e.depth_len as usize;
        let normals = &m.blobs[at..at + e.normal_len as usize];
        at += e.normal_len as usize;
        let mut layer_blobs = Vec::new();
        for l in &e.layers {
            let mut take = |n: u32| {
                let b = &m.blobs[at..at + n as usize];
                at += n as usize;
                b
            };
            layer_blobs.push((take(l.color_len), take(l.front_len), take(l.back_len)));
        }
        // The blobs hold the rectangle sent: the whole frame, or the crop.
        let r = e.crop.unwrap_or(crate::crop::Rect { x: 0, y: 0, w: e.width, h: e.height });
        let (bw, bh) = (r.w.max(1), r.h.max(1));
        let (color, depth, oct) = if r.area() == 0 {
            (Vec::new(), reprojection::DepthBuffer::new(e.precision, 0), e.shading.map(|_| Vec::new()))
        } else {
            (
                codec::decode_color(color, bw, bh, e.color_codec)?,
                codec::decode_depth(depth, bw, bh, e.precision, e.depth_codec)?,
                e.shading.map(|_| codec::decode_normals(normals, bw, bh)).transpose()?,
            )
        };
        let (color, depth, oct) = match e.crop {
            None => (color, depth, oct),
            Some(r) => crate::crop::place(e.width, e.height, r, &color, &depth, oct.as_deref()),
        };
        let normals = e.shading.zip(oct).map(|(shading, oct)| reprojection::Normals { shading, oct });
        let mut layers = Vec::new();
        for (c, front, back) in layer_blobs {
            let l = if r.area() == 0 {
                reprojection::Layer::new(e.precision, 0)
            } else {
                reprojection::Layer {
                    color: codec::decode_color(c, bw, bh, e.color_codec)?,
                    front: codec::decode_depth(front, bw, bh, e.precision, e.depth_codec)?,
                    back: codec::decode_depth(back, bw, bh, e.precision, e.depth_codec)?,
                }
            };
            layers.push(match e.crop {
                None => l,
                Some(r) => crate::crop::place_layer(e.width, e.height, r, &l),
            });
        }
        let eye_index = eyes.len();
        let frame = Frame25D {
            width: e.width,
            height: e.height,
            color,
            depth,
            depth_range: e.depth_range,
            view: e.view,
            proj: e.proj,
            viewport: e.viewport,
            eye: e.eye,
            timestamp_ns: h.timestamp_ns,
            normals,
            layers,
            why: e.why.clone(),
        };
        frame.check_layers().map_err(|error| SessionError::Layers { eye: eye_index, error })?;
        eyes.push(frame);
        content.push(e.crop.map(|r| ContentRect { x0: r.x, x1: r.x + r.w, y0: r.y, y1: r.y + r.h }));
        render_ms.push(e.render_ms);
        compress_ms.push(e.compress_ms);
    }
    Ok(FramePair {
        timestamp_ns: h.timestamp_ns,
        request: h.request,
        eyes,
        render_ms,
        compress_ms,
        received_ns: 0,
        step: h.step,
        content,
    })
}
