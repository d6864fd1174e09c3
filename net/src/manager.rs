//! The resource manager (thesis 4.6): render servers join a pool — found over mDNS or named on
//! the command line — and the manager pairs each client's request with a free server that
//! offers the volume and backend asked for, or queues it and says where it stands.
//!
//! The manager hands out addresses; frames never pass through it. A client holds its server
//! while its manager connection stays open. Every `poll` the manager asks each server for its
//! [`ServerStatus`], which is its health check too: a server that refuses the connection, or
//! does not answer three polls running, leaves the pool, and its clients are told (`Lost`).
//! Servers that join or come back are used at once: a queue is served in order, whenever a
//! client leaves, a poll completes or an announcement arrives.

use crate::discovery::{self, Browser, Discovered};
use crate::wire::{
    self, AssignRequest, Assigned, ErrorCode, ErrorMsg, Kind, Lost, Message, Queued, ServerStatus, WireError,
};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch, Notify};

/// No client message to a manager is anywhere near this; larger ones are cut off unread.
const MAX_CLIENT_MESSAGE: usize = 16 << 10;
/// Timeouts in a row before a server that does not answer leaves the pool.
const STRIKES: u32 = 3;

#[derive(Clone, Debug)]
pub struct ManagerConfig {
    pub bind: SocketAddr,
    /// Servers named on the command line; probed whether or not they announce themselves.
    pub servers: Vec<SocketAddr>,
    /// The mDNS pool to browse for servers; `None`: only `servers`.
    pub pool: Option<String>,
    pub poll: Duration,
    pub probe_timeout: Duration,
    /// A client must ask within this long after connecting.
    pub request_timeout: Duration,
    /// Clients that may wait at once; one more is refused with a message.
    pub max_waiting: usize,
}

impl Default for ManagerConfig {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1:7430".parse().expect("a socket address"),
            servers: Vec::new(),
            pool: Some(discovery::DEFAULT_POOL.into()),
            poll: Duration::from_millis(250),
            probe_timeout: Duration::from_millis(800),
            request_timeout: Duration::from_secs(5),
            max_waiting: 1024,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ManagerError {
    #[error("cannot listen on {0}: {1}")]
    Bind(SocketAddr, std::io::Error),
    #[error(transparent)]
    Discovery(#[from] discovery::DiscoveryError),
}

#[derive(Default, Debug)]
pub struct ManagerStats {
    pub assigned: AtomicU64,
    pub queued: AtomicU64,
    pub lost: AtomicU64,
    pub servers_joined: AtomicU64,
    pub servers_left: AtomicU64,
}

/// One server of the pool as the manager sees it.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct PoolServer {
    pub addr: SocketAddr,
    pub status: ServerStatus,
    /// Clients the manager sent there that still hold it.
    pub assigned: u32,
}

pub struct Manager {
    addr: SocketAddr,
    pool: Arc<Mutex<Pool>>,
    stats: Arc<ManagerStats>,
    stop: watch::Sender<bool>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Manager {
    pub async fn start(cfg: ManagerConfig) -> Result<Manager, ManagerError> {
        let listener = TcpListener::bind(cfg.bind).await.map_err(|e| ManagerError::Bind(cfg.bind, e))?;
        let addr = listener.local_addr().map_err(|e| ManagerError::Bind(cfg.bind, e))?;
        let stats = Arc::new(ManagerStats::default());
        let wake = Arc::new(Notify::new());
        let pool = Arc::new(Mutex::new(Pool::new(&cfg.servers, stats.clone(), wake.clone())));
        let (stop, stop_rx) = watch::channel(false);
        let mut tasks = vec![
            tokio::spawn(accept_loop(listener, pool.clone(), cfg.request_timeout, cfg.max_waiting, stop_rx.clone())),
            tokio::spawn(poll_loop(pool.clone(), cfg.poll, cfg.probe_timeout, wake.clone(), stop_rx.clone())),
        ];
        if let Some(p) = &cfg.pool {
            let browser = Browser::start(discovery::SERVER_TYPE, p)?;
            tasks.push(tokio::spawn(browse_loop(browser, pool.clone(), wake, stop_rx)));
        }
        tracing::info!("manager on {addr}");
        Ok(Manager { addr, pool, stats, stop, tasks })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn stats(&self) -> &Arc<ManagerStats> {
        &self.stats
    }

    /// The servers in the pool now, by address.
    pub fn servers(&self) -> Vec<PoolServer> {
        let Ok(p) = self.pool.lock() else { return Vec::new() };
        p.servers
            .iter()
            .map(|(a, s)| PoolServer { addr: *a, status: s.status.clone(), assigned: s.assigned.len() as u32 })
            .collect()
    }

    /// Clients waiting for a server.
    pub fn waiting(&self) -> usize {
        self.pool.lock().map_or(0, |p| p.queue.len())
    }

    pub async fn shutdown(self) {
        let _ = self.stop.send(true);
        for t in self.tasks {
            t.abort();
            let _ = t.await;
        }
    }
}

enum Event {
    Queued(Queued),
    Assigned(Assigned),
    Lost(Lost),
}

struct Waiter {
    id: u64,
    want: AssignRequest,
    tx: mpsc::UnboundedSender<Event>,
    told: Option<Queued>,
}

struct Entry {
    status: ServerStatus,
    /// Client ids holding this server.
    assigned: Vec<u64>,
    strikes: u32,
}

struct Pool {
    /// Named on the command line: probed always.
    fixed: Vec<SocketAddr>,
    /// Found on mDNS, by instance name.
    announced: HashMap<String, SocketAddr>,
    servers: BTreeMap<SocketAddr, Entry>,
    queue: VecDeque<Waiter>,
    /// Assigned clients: their server and their channel.
    sessions: HashMap<u64, (SocketAddr, mpsc::UnboundedSender<Event>)>,
    next_id: u64,
    stats: Arc<ManagerStats>,
    /// Asks the poller for fresh statuses now.
    wake: Arc<Notify>,
}

impl Pool {
    fn new(fixed: &[SocketAddr], stats: Arc<ManagerStats>, wake: Arc<Notify>) -> Pool {
        Pool {
            fixed: fixed.to_vec(),
            announced: HashMap::new(),
            servers: BTreeMap::new(),
            queue: VecDeque::new(),
            sessions: HashMap::new(),
            next_id: 1,
            stats,
            wake,
        }
    }

    fn probe_set(&self) -> Vec<SocketAddr> {
        let mut v: Vec<_> = self.fixed.iter().chain(self.announced.values()).copied().collect();
        v.sort();
        v.dedup();
        v
    }

    fn enqueue(&mut self, want: AssignRequest, tx: mpsc::UnboundedSender<Event>) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        self.queue.push_back(Waiter { id, want, tx, told: None });
        self.stats.queued.fetch_add(1, Ordering::Relaxed);
        self.dispatch();
        id
    }

    /// A client left (or asks again): its place in the queue or its server is given back.
    fn release(&mut self, id: u64) {
        self.queue.retain(|w| w.id != id);
        if let Some((addr, _)) = self.sessions.remove(&id) {
            if let Some(s) = self.servers.get_mut(&addr) {
                s.assigned.retain(|c| *c != id);
            }
            // The seat is given again only once the server itself says it is free: a client
            // also leaves because its server died, and that server must not get the next one.
            self.wake.notify_one();
        }
        self.dispatch();
    }

    fn server_up(&mut self, addr: SocketAddr, status: ServerStatus) {
        match self.servers.get_mut(&addr) {
            Some(s) => {
                s.status = status;
                s.strikes = 0;
            }
            None => {
                tracing::info!("server {} at {addr} joined the pool ({} volumes)", status.server, status.volumes.len());
                self.stats.servers_joined.fetch_add(1, Ordering::Relaxed);
                self.servers.insert(addr, Entry { status, assigned: Vec::new(), strikes: 0 });
            }
        }
        self.dispatch();
    }

    /// A probe failed: `hard` (refused, reset, a garbled answer) removes it now, a timeout
    /// after [`STRIKES`] in a row.
    fn server_failed(&mut self, addr: SocketAddr, hard: bool, reason: &str) {
        let Some(s) = self.servers.get_mut(&addr) else { return };
        s.strikes += 1;
        if hard || s.strikes >= STRIKES {
            self.server_down(addr, reason);
        }
    }

    fn server_down(&mut self, addr: SocketAddr, reason: &str) {
        let Some(s) = self.servers.remove(&addr) else { return };
        tracing::warn!("server {} at {addr} left the pool: {reason}", s.status.server);
        self.stats.servers_left.fetch_add(1, Ordering::Relaxed);
        for id in s.assigned {
            if let Some((_, tx)) = self.sessions.remove(&id) {
                self.stats.lost.fetch_add(1, Ordering::Relaxed);
                let _ = tx.send(Event::Lost(Lost { server: s.status.server.clone(), reason: reason.into() }));
            }
        }
        self.dispatch();
    }

    fn offers(s: &Entry, want: &AssignRequest) -> bool {
        want.volume.as_ref().is_none_or(|v| s.status.volumes.contains(v))
            && want.backend.as_ref().is_none_or(|b| *b == s.status.backend)
    }

    fn free(s: &Entry) -> u32 {
        s.status.max_clients.saturating_sub(s.status.clients.max(s.assigned.len() as u32))
    }

    /// Serves the queue in order: each waiter gets the matching server with the most free
    /// places; a waiter nothing fits keeps its place without holding up those behind it.
    fn dispatch(&mut self) {
        let mut waiting = VecDeque::new();
        while let Some(mut w) = self.queue.pop_front() {
            let best = self
                .servers
                .iter()
                .filter(|(_, s)| Self::offers(s, &w.want) && Self::free(s) > 0)
                .max_by_key(|(a, s)| (Self::free(s), std::cmp::Reverse(**a)))
                .map(|(a, _)| *a);
            match best {
                Some(addr) => {
                    let s = self.servers.get_mut(&addr).expect("the server just found");
                    s.assigned.push(w.id);
                    let a = Assigned { server: s.status.server.clone(), addr };
                    if w.tx.send(Event::Assigned(a)).is_ok() {
                        self.stats.assigned.fetch_add(1, Ordering::Relaxed);
                        self.sessions.insert(w.id, (addr, w.tx));
                    } else {
                        s.assigned.retain(|c| *c != w.id);
                    }
                }
                None => {
                    let offering = self.servers.values().filter(|s| Self::offers(s, &w.want)).count();
                    let reason = if offering == 0 {
                        format!("no server in the pool offers {}", describe(&w.want))
                    } else {
                        let what = describe(&w.want);
                        if offering == 1 {
                            format!("the one server that offers {what} is busy")
                        } else {
                            format!("all {offering} servers that offer {what} are busy")
                        }
                    };
                    let q = Queued { position: waiting.len() as u32 + 1, reason };
                    if w.told.as_ref() != Some(&q) {
                        let _ = w.tx.send(Event::Queued(q.clone()));
                        w.told = Some(q);
                    }
                    waiting.push_back(w);
                }
            }
        }
        self.queue = waiting;
    }
}

fn describe(w: &AssignRequest) -> String {
    match (&w.volume, &w.backend) {
        (None, None) => "any volume".into(),
        (Some(v), None) => v.clone(),
        (None, Some(b)) => format!("a {b} backend"),
        (Some(v), Some(b)) => format!("{v} on a {b} backend"),
    }
}

async fn accept_loop(
    listener: TcpListener,
    pool: Arc<Mutex<Pool>>,
    request_timeout: Duration,
    max_waiting: usize,
    mut stop: watch::Receiver<bool>,
) {
    loop {
        tokio::select! {
            _ = stop.changed() => return,
            acc = listener.accept() => match acc {
                Ok((sock, peer)) => {
                    let pool = pool.clone();
                    tokio::spawn(async move {
                        if let Err(e) = client_task(sock, pool, request_timeout, max_waiting).await {
                            tracing::info!("manager client {peer}: {e}");
                        }
                    });
                }
                Err(e) => tracing::warn!("manager: accept failed: {e}"),
            },
        }
    }
}

/// Removes the client from the pool however its task ends.
struct Ticket {
    pool: Arc<Mutex<Pool>>,
    id: Option<u64>,
}

impl Drop for Ticket {
    fn drop(&mut self) {
        if let (Some(id), Ok(mut p)) = (self.id, self.pool.lock()) {
            p.release(id);
        }
    }
}

async fn client_task(
    sock: TcpStream,
    pool: Arc<Mutex<Pool>>,
    request_timeout: Duration,
    max_waiting: usize,
) -> Result<(), String> {
    let _ = sock.set_nodelay(true);
    let (mut rd, mut wr) = sock.into_split();
    let first = tokio::time::timeout(request_timeout, wire::read_message_limited(&mut rd, MAX_CLIENT_MESSAGE))
        .await
        .map_err(|_| "no request within the timeout".to_string())?
        .map_err(|e| e.to_string())?;
    let (tx, mut rx) = mpsc::unbounded_channel();
    let mut ticket = Ticket { pool: pool.clone(), id: None };
    let ask = |m: &Message, ticket: &mut Ticket| -> Result<(), String> {
        let want: AssignRequest = m.expect(Kind::Assign).map_err(|e| e.to_string())?;
        let mut p = pool.lock().map_err(|_| "poisoned")?;
        if let Some(old) = ticket.id.take() {
            p.release(old);
        }
        if p.queue.len() >= max_waiting {
            return Err(format!("the manager's queue is full ({max_waiting} clients wait); try again later"));
        }
        tracing::info!("client '{}' asks for {}", want.client, describe(&want));
        ticket.id = Some(p.enqueue(want, tx.clone()));
        Ok(())
    };
    if let Err(e) = ask(&first, &mut ticket) {
        let m = Message::new(Kind::Error, &ErrorMsg::new(ErrorCode::Full, e.clone()), Vec::new());
        let _ = tokio::time::timeout(Duration::from_millis(200), wire::write_message(&mut wr, &m)).await;
        return Err(e);
    }
    loop {
        tokio::select! {
            ev = rx.recv() => {
                let Some(ev) = ev else { return Ok(()) };
                let m = match ev {
                    Event::Queued(q) => Message::new(Kind::Queued, &q, Vec::new()),
                    Event::Assigned(a) => Message::new(Kind::Assigned, &a, Vec::new()),
                    Event::Lost(l) => Message::new(Kind::Lost, &l, Vec::new()),
                };
                tokio::time::timeout(Duration::from_secs(5), wire::write_message(&mut wr, &m))
                    .await
                    .map_err(|_| "a client that does not read".to_string())?
                    .map_err(|e| e.to_string())?;
            }
            m = wire::read_message_limited(&mut rd, MAX_CLIENT_MESSAGE) => match m {
                Ok(m) if m.kind == Kind::Bye => return Ok(()),
                Ok(m) => if let Err(e) = ask(&m, &mut ticket) {
                    let m = Message::new(Kind::Error, &ErrorMsg::new(ErrorCode::Full, e.clone()), Vec::new());
                    let _ = tokio::time::timeout(Duration::from_millis(200), wire::write_message(&mut wr, &m)).await;
                    return Err(e);
                },
                Err(WireError::Closed) => return Ok(()),
                Err(e) => return Err(e.to_string()),
            },
        }
    }
}

/// Asks one server for its status.
pub async fn probe(addr: SocketAddr, timeout: Duration) -> Result<ServerStatus, ProbeError> {
    let run = async {
        let mut sock = TcpStream::connect(addr).await.map_err(ProbeError::Connect)?;
        wire::write_message(&mut sock, &Message::new(Kind::Status, &(), Vec::new())).await?;
        let m = wire::read_message_limited(&mut sock, 1 << 20).await?;
        if m.kind == Kind::Error {
            return Err(ProbeError::Refused(m.decode::<ErrorMsg>()?.message));
        }
        Ok(m.expect::<ServerStatus>(Kind::StatusReply)?)
    };
    tokio::time::timeout(timeout, run).await.map_err(|_| ProbeError::Timeout(timeout))?
}

#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    #[error("connect: {0}")]
    Connect(std::io::Error),
    #[error("{0}")]
    Wire(#[from] WireError),
    #[error("it said: {0}")]
    Refused(String),
    #[error("no status within {0:?}")]
    Timeout(Duration),
}

async fn poll_loop(
    pool: Arc<Mutex<Pool>>,
    every: Duration,
    timeout: Duration,
    wake: Arc<Notify>,
    mut stop: watch::Receiver<bool>,
) {
    loop {
        let addrs = match pool.lock() {
            Ok(p) => p.probe_set(),
            Err(_) => return,
        };
        let mut probes = tokio::task::JoinSet::new();
        for a in addrs {
            probes.spawn(async move { (a, probe(a, timeout).await) });
        }
        while let Some(Ok((addr, r))) = probes.join_next().await {
            let Ok(mut p) = pool.lock() else { return };
            match r {
                Ok(status) => p.server_up(addr, status),
                Err(e) => p.server_failed(addr, !matches!(e, ProbeError::Timeout(_)), &e.to_string()),
            }
        }
        tokio::select! {
            _ = stop.changed() => return,
            _ = tokio::time::sleep(every) => {}
            _ = wake.notified() => {}
        }
    }
}

async fn browse_loop(mut browser: Browser, pool: Arc<Mutex<Pool>>, wake: Arc<Notify>, mut stop: watch::Receiver<bool>) {
    loop {
        let d = tokio::select! {
            _ = stop.changed() => return,
            d = browser.next() => d,
        };
        let Some(d) = d else { return };
        let Ok(mut p) = pool.lock() else { return };
        match d {
            Discovered::Up(a) if a.backend == "manager" => {}
            Discovered::Up(a) => {
                tracing::info!("mDNS: {} at {}", a.name, a.socket_addr());
                let addr = a.socket_addr();
                p.announced.insert(a.name, addr);
                wake.notify_one();
            }
            Discovered::Down(name) => {
                if let Some(addr) = p.announced.remove(&name) {
                    if !p.fixed.contains(&addr) {
                        p.server_down(addr, "it said goodbye on mDNS");
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(name: &str, volumes: &[&str], clients: u32, max: u32) -> ServerStatus {
        ServerStatus {
            server: name.into(),
            backend: "cpu".into(),
            volumes: volumes.iter().map(|v| v.to_string()).collect(),
            clients,
            max_clients: max,
            token: false,
            tls: false,
        }
    }

    fn want(volume: Option<&str>) -> AssignRequest {
        AssignRequest { client: "c".into(), volume: volume.map(String::from), backend: None }
    }

    fn last(rx: &mut mpsc::UnboundedReceiver<Event>) -> Option<Event> {
        let mut e = None;
        while let Ok(x) = rx.try_recv() {
            e = Some(x);
        }
        e
    }

    #[test]
    fn the_queue_is_served_in_order_and_a_waiter_nothing_fits_holds_up_nobody() {
        let mut p = Pool::new(&[], Arc::new(ManagerStats::default()), Arc::new(Notify::new()));
        let (a, b): (SocketAddr, SocketAddr) = ("127.0.0.1:1".parse().unwrap(), "127.0.0.1:2".parse().unwrap());
        p.server_up(a, status("a", &["x"], 0, 1));
        let mut rx: Vec<_> = (0..3).map(|_| mpsc::unbounded_channel()).collect();
        let ids: Vec<u64> = [Some("y"), Some("x"), Some("x")]
            .iter()
            .zip(&rx)
            .map(|(v, (tx, _))| p.enqueue(want(*v), tx.clone()))
            .collect();
        // y is offered nowhere: it waits first in line, and x goes past it to a.
        assert!(
            matches!(last(&mut rx[0].1), Some(Event::Queued(q)) if q.position == 1 && q.reason.contains("no server"))
        );
        assert!(matches!(last(&mut rx[1].1), Some(Event::Assigned(s)) if s.addr == a));
        assert!(matches!(last(&mut rx[2].1), Some(Event::Queued(q)) if q.position == 2 && q.reason.contains("busy")));
        // A server offering both joins: the first in line gets it.
        p.server_up(b, status("b", &["x", "y"], 0, 1));
        assert!(matches!(last(&mut rx[0].1), Some(Event::Assigned(s)) if s.addr == b));
        assert!(matches!(last(&mut rx[2].1), Some(Event::Queued(q)) if q.position == 1), "it moved up");
        // The client on a leaves: the third gets a as soon as a confirms it is free.
        p.server_up(a, status("a", &["x"], 1, 1));
        p.release(ids[1]);
        assert!(last(&mut rx[2].1).is_none(), "a still counts the client that left");
        p.server_up(a, status("a", &["x"], 0, 1));
        assert!(matches!(last(&mut rx[2].1), Some(Event::Assigned(s)) if s.addr == a));
        // b dies: its client is told, and the pool forgets b.
        p.server_failed(b, true, "refused");
        assert!(matches!(last(&mut rx[0].1), Some(Event::Lost(l)) if l.server == "b"));
        assert_eq!(p.servers.len(), 1);
        assert!(p.queue.is_empty());
    }

    #[test]
    fn clients_the_server_counts_itself_take_places_too_and_timeouts_need_three_strikes() {
        let mut p = Pool::new(&[], Arc::new(ManagerStats::default()), Arc::new(Notify::new()));
        let a: SocketAddr = "127.0.0.1:1".parse().unwrap();
        p.server_up(a, status("a", &["x"], 2, 2));
        let (tx, mut rx) = mpsc::unbounded_channel();
        p.enqueue(want(None), tx);
        assert!(matches!(last(&mut rx), Some(Event::Queued(_))), "two direct clients fill it");
        p.server_failed(a, false, "slow");
        p.server_failed(a, false, "slow");
        assert_eq!(p.servers.len(), 1);
        p.server_up(a, status("a", &["x"], 1, 2));
        assert!(matches!(last(&mut rx), Some(Event::Assigned(_))));
        for _ in 0..STRIKES {
            p.server_failed(a, false, "slow");
        }
        assert!(p.servers.is_empty());
        assert!(matches!(last(&mut rx), Some(Event::Lost(_))));
    }
}
