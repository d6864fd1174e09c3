//! Zero-configuration discovery (thesis 4.6): servers and managers announce themselves over
//! mDNS/DNS-SD (the `mdns-sd` crate), and browsers turn what they hear into [`Announcement`]s.
//!
//! TXT keys: `proto` (the wire version), `pool`, `backend` (cpu, gpu, mpi), `ranks` (mpi),
//! `volumes` (comma-separated, cut to fit one TXT string; `more` counts the rest), `token` and
//! `tls` (`yes`/`no`), `max_clients`. What does not parse is ignored with a log line: a LAN
//! carries whatever anyone sends.

use mdns_sd::{ResolvedService, ServiceDaemon, ServiceEvent, ServiceInfo};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::time::{Duration, Instant};

pub const SERVER_TYPE: &str = "_voxwarp._tcp.local.";
pub const MANAGER_TYPE: &str = "_voxwarp-mgr._tcp.local.";
/// Servers and managers of one pool find each other; other pools on the LAN are not seen.
pub const DEFAULT_POOL: &str = "default";
/// One TXT string holds at most 255 bytes, key included.
const TXT_MAX: usize = 255;

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Announcement {
    /// The instance name, unique on the LAN.
    pub name: String,
    pub addr: IpAddr,
    pub port: u16,
    /// `cpu`, `gpu`, `mpi`; `manager` for a manager.
    pub backend: String,
    /// MPI ranks, for `mpi`.
    pub ranks: Option<u32>,
    pub volumes: Vec<String>,
    /// Volumes that did not fit the TXT record.
    pub more_volumes: u32,
    pub token: bool,
    pub tls: bool,
    pub max_clients: Option<u32>,
    pub pool: String,
}

impl Announcement {
    pub fn socket_addr(&self) -> SocketAddr {
        SocketAddr::new(self.addr, self.port)
    }

    fn txt(&self) -> Vec<(String, String)> {
        let mut t = vec![
            ("proto".to_string(), crate::wire::VERSION.to_string()),
            ("pool".into(), self.pool.clone()),
            ("backend".into(), self.backend.clone()),
            ("token".into(), yes_no(self.token).into()),
            ("tls".into(), yes_no(self.tls).into()),
        ];
        if let Some(r) = self.ranks {
            t.push(("ranks".into(), r.to_string()));
        }
        if let Some(m) = self.max_clients {
            t.push(("max_clients".into(), m.to_string()));
        }
        let mut list = String::new();
        let mut more = self.more_volumes;
        for v in &self.volumes {
            let room = TXT_MAX - "volumes=".len();
            if v.contains(',') || list.len() + v.len() + 1 > room {
                more += 1;
                continue;
            }
            if !list.is_empty() {
                list.push(',');
            }
            list.push_str(v);
        }
        t.push(("volumes".into(), list));
        if more > 0 {
            t.push(("more".into(), more.to_string()));
        }
        t
    }
}

fn yes_no(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum BadAnnouncement {
    #[error("{name}: port 0")]
    Port0 { name: String },
    #[error("{name}: no address")]
    NoAddress { name: String },
    #[error("{name}: no '{key}' in its TXT record")]
    Missing { name: String, key: &'static str },
    #[error("{name}: TXT '{key}' = {value:?} is not {want}")]
    Bad { name: String, key: &'static str, value: String, want: &'static str },
    #[error("{name}: speaks protocol {got}, this is {}", crate::wire::VERSION)]
    Version { name: String, got: String },
    #[error("{name}: a second announcement at {second}, the name is taken by {first}")]
    Duplicate { name: String, first: SocketAddr, second: SocketAddr },
}

#[derive(Debug, thiserror::Error)]
pub enum DiscoveryError {
    #[error("mDNS: {0}")]
    Mdns(#[from] mdns_sd::Error),
    #[error("mDNS: the instance name {0:?} is not a valid DNS-SD name")]
    Name(String),
}

/// This machine's name, for default instance names.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "host".into())
}

/// The instance name of `svc`, without the service type.
fn instance(fullname: &str) -> String {
    let t = [SERVER_TYPE, MANAGER_TYPE].into_iter().find(|t| fullname.ends_with(t));
    let name = t.map_or(fullname, |t| fullname[..fullname.len() - t.len()].trim_end_matches('.'));
    name.replace("\\.", ".").replace("\\\\", "\\")
}

/// What a resolved service says, or why it is not a voxwarp announcement.
pub fn parse(r: &ResolvedService) -> Result<Announcement, BadAnnouncement> {
    let name = instance(&r.fullname);
    let txt = |key| r.txt_properties.get_property_val_str(key);
    let need = |key: &'static str| txt(key).ok_or_else(|| BadAnnouncement::Missing { name: name.clone(), key });
    let bad = |key, value: &str, want| BadAnnouncement::Bad { name: name.clone(), key, value: value.into(), want };
    let proto = need("proto")?;
    if proto != crate::wire::VERSION.to_string() {
        return Err(BadAnnouncement::Version { name, got: proto.into() });
    }
    if r.port == 0 {
        return Err(BadAnnouncement::Port0 { name });
    }
    let backend = need("backend")?;
    if !["cpu", "gpu", "mpi", "manager"].contains(&backend) {
        return Err(bad("backend", backend, "cpu, gpu, mpi or manager"));
    }
    let flag = |key: &'static str| match txt(key) {
        Some("yes") => Ok(true),
        Some("no") | None => Ok(false),
        Some(v) => Err(bad(key, v, "yes or no")),
    };
    let number = |key: &'static str| match txt(key) {
        None => Ok(None),
        Some(v) => v.parse::<u32>().map(Some).map_err(|_| bad(key, v, "a count")),
    };
    let ranks = number("ranks")?;
    if backend == "mpi" && ranks.is_none_or(|r| r == 0) {
        return Err(BadAnnouncement::Missing { name, key: "ranks" });
    }
    let volumes = txt("volumes").unwrap_or("").split(',').filter(|v| !v.is_empty()).map(String::from).collect();
    // Loopback first: it is in the set only when the announcer is on this machine.
    let mut addrs: Vec<IpAddr> = r.addresses.iter().map(|a| a.to_ip_addr()).collect();
    addrs.sort_by_key(|a| (!a.is_loopback(), a.is_ipv6(), *a));
    let addr = *addrs.first().ok_or_else(|| BadAnnouncement::NoAddress { name: name.clone() })?;
    Ok(Announcement {
        addr,
        port: r.port,
        backend: backend.into(),
        ranks,
        volumes,
        more_volumes: number("more")?.unwrap_or(0),
        token: flag("token")?,
        tls: flag("tls")?,
        max_clients: number("max_clients")?,
        pool: txt("pool").unwrap_or(DEFAULT_POOL).into(),
        name,
    })
}

/// Announces one service while it lives; dropping it sends the goodbye.
pub struct Announcer {
    daemon: ServiceDaemon,
    fullname: String,
}

impl Announcer {
    /// `a.addr` unspecified (0.0.0.0) announces every interface's address.
    pub fn start(service_type: &str, a: &Announcement) -> Result<Announcer, DiscoveryError> {
        let daemon = ServiceDaemon::new()?;
        // A host name of our own: two announcers on one machine must not fight over one A record.
        let host = format!("voxwarp-{}-{}.local.", std::process::id(), a.port);
        let props: Vec<(String, String)> = a.txt();
        let props: Vec<(&str, &str)> = props.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
        let ip = if a.addr.is_unspecified() { String::new() } else { a.addr.to_string() };
        let mut info = ServiceInfo::new(service_type, &a.name, &host, ip.as_str(), a.port, &props[..])
            .map_err(|_| DiscoveryError::Name(a.name.clone()))?;
        if a.addr.is_unspecified() {
            info = info.enable_addr_auto();
        }
        let fullname = info.get_fullname().to_string();
        daemon.register(info)?;
        tracing::info!("announcing {fullname} on mDNS");
        Ok(Announcer { daemon, fullname })
    }
}

impl Drop for Announcer {
    fn drop(&mut self) {
        if let Ok(rx) = self.daemon.unregister(&self.fullname) {
            // The goodbye goes out before the daemon stops; a browser then drops us at once.
            let _ = rx.recv_timeout(Duration::from_millis(500));
        }
        let _ = self.daemon.shutdown();
    }
}

/// What a browser saw change.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Discovered {
    Up(Announcement),
    /// The instance name of a service that said goodbye or expired.
    Down(String),
}

/// Browses one service type in one pool, and keeps what is live.
pub struct Browser {
    daemon: ServiceDaemon,
    rx: mdns_sd::Receiver<ServiceEvent>,
    live: Live,
}

/// The live services of one pool, by instance name.
struct Live {
    pool: String,
    map: HashMap<String, Announcement>,
}

impl Browser {
    pub fn start(service_type: &str, pool: &str) -> Result<Browser, DiscoveryError> {
        let daemon = ServiceDaemon::new()?;
        let rx = daemon.browse(service_type)?;
        Ok(Browser { daemon, rx, live: Live::new(pool) })
    }

    /// The next change; `None` once the daemon has stopped.
    pub async fn next(&mut self) -> Option<Discovered> {
        loop {
            let ev = self.rx.recv_async().await.ok()?;
            if let Some(d) = self.live.handle(ev) {
                return Some(d);
            }
        }
    }

    /// Everything announced within `wait`, sorted by name.
    pub fn collect(service_type: &str, pool: &str, wait: Duration) -> Result<Vec<Announcement>, DiscoveryError> {
        let mut b = Browser::start(service_type, pool)?;
        let end = Instant::now() + wait;
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            match b.rx.recv_timeout(left) {
                Ok(ev) => {
                    b.live.handle(ev);
                }
                Err(_) => break,
            }
        }
        let mut v: Vec<_> = b.live.map.values().cloned().collect();
        v.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(v)
    }

    /// Waits up to `wait` for the first announcement that `accept` takes.
    pub fn first(
        service_type: &str,
        pool: &str,
        wait: Duration,
        accept: impl Fn(&Announcement) -> bool,
    ) -> Result<Option<Announcement>, DiscoveryError> {
        let mut b = Browser::start(service_type, pool)?;
        let end = Instant::now() + wait;
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            match b.rx.recv_timeout(left) {
                Ok(ev) => {
                    if let Some(Discovered::Up(a)) = b.live.handle(ev) {
                        if accept(&a) {
                            return Ok(Some(a));
                        }
                    }
                }
                Err(_) => break,
            }
        }
        Ok(None)
    }
}

impl Live {
    fn new(pool: &str) -> Live {
        Live { pool: pool.into(), map: HashMap::new() }
    }

    fn handle(&mut self, ev: ServiceEvent) -> Option<Discovered> {
        match ev {
            // Another pool's announcements are none of this browser's business, good or bad.
            ServiceEvent::ServiceResolved(r)
                if r.txt_properties.get_property_val_str("pool").unwrap_or(DEFAULT_POOL) != self.pool =>
            {
                None
            }
            ServiceEvent::ServiceResolved(r) => match parse(&r) {
                Err(e) => {
                    tracing::warn!("mDNS: ignored {e}");
                    None
                }
                Ok(a) => match self.map.get(&a.name) {
                    Some(first) if first.socket_addr() != a.socket_addr() => {
                        let e = BadAnnouncement::Duplicate {
                            name: a.name.clone(),
                            first: first.socket_addr(),
                            second: a.socket_addr(),
                        };
                        tracing::warn!("mDNS: ignored {e}");
                        None
                    }
                    Some(first) if *first == a => None,
                    _ => {
                        self.map.insert(a.name.clone(), a.clone());
                        Some(Discovered::Up(a))
                    }
                },
            },
            ServiceEvent::ServiceRemoved(_, fullname) => {
                let name = instance(&fullname);
                self.map.remove(&name).map(|_| Discovered::Down(name))
            }
            _ => None,
        }
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.daemon.shutdown();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolved(name: &str, port: u16, txt: &[(&str, &str)]) -> ResolvedService {
        ServiceInfo::new(SERVER_TYPE, name, "h.local.", "127.0.0.1", port, txt).unwrap().as_resolved_service()
    }

    fn good() -> Announcement {
        Announcement {
            name: "lab server.2".into(),
            addr: "127.0.0.1".parse().unwrap(),
            port: 7420,
            backend: "cpu".into(),
            ranks: None,
            volumes: vec!["builtin:sphere".into(), "brain.den".into()],
            more_volumes: 0,
            token: true,
            tls: false,
            max_clients: Some(4),
            pool: "lab".into(),
        }
    }

    fn txt_of(a: &Announcement) -> Vec<(String, String)> {
        a.txt()
    }

    fn resolved_of(a: &Announcement) -> ResolvedService {
        let t = txt_of(a);
        let t: Vec<(&str, &str)> = t.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
        resolved(&a.name, a.port, &t)
    }

    #[test]
    fn an_announcement_round_trips_through_its_txt_record() {
        let a = good();
        assert_eq!(parse(&resolved_of(&a)), Ok(a));
    }

    #[test]
    fn a_long_volume_list_is_cut_to_one_txt_string_and_counted() {
        let mut a = good();
        a.volumes = (0..40).map(|k| format!("volumes/series-{k:03}.nrrd")).collect();
        a.volumes.push("a,b.raw".into());
        let txt = txt_of(&a);
        assert!(txt.iter().all(|(k, v)| k.len() + 1 + v.len() <= TXT_MAX));
        let back = parse(&resolved_of(&a)).unwrap();
        assert!(back.volumes.len() > 5 && back.volumes.len() < 40, "{}", back.volumes.len());
        assert_eq!(back.volumes[..], a.volumes[..back.volumes.len()]);
        assert_eq!(back.volumes.len() as u32 + back.more_volumes, 41);
    }

    #[test]
    fn bad_announcements_are_refused_with_what_is_wrong() {
        let base = [("proto", "1"), ("backend", "cpu")];
        assert!(parse(&resolved("ok", 9, &base)).is_ok());
        let with = |k: &'static str, v: &'static str| {
            let mut t: Vec<(&str, &str)> = base.iter().copied().filter(|(key, _)| *key != k).collect();
            t.push((k, v));
            parse(&resolved("x", 9, &t)).unwrap_err()
        };
        assert!(matches!(parse(&resolved("x", 0, &base)), Err(BadAnnouncement::Port0 { .. })));
        assert!(matches!(
            parse(&resolved("x", 9, &[("proto", "1")])),
            Err(BadAnnouncement::Missing { key: "backend", .. })
        ));
        assert!(matches!(
            parse(&resolved("x", 9, &[("backend", "cpu")])),
            Err(BadAnnouncement::Missing { key: "proto", .. })
        ));
        assert!(matches!(with("proto", "99"), BadAnnouncement::Version { .. }));
        assert!(matches!(with("backend", "quantum"), BadAnnouncement::Bad { key: "backend", .. }));
        assert!(matches!(with("token", "maybe"), BadAnnouncement::Bad { key: "token", .. }));
        assert!(matches!(with("max_clients", "lots"), BadAnnouncement::Bad { key: "max_clients", .. }));
        assert!(matches!(with("max_clients", "-1"), BadAnnouncement::Bad { key: "max_clients", .. }));
        assert!(matches!(with("backend", "mpi"), BadAnnouncement::Missing { key: "ranks", .. }));
        assert!(with("backend", "quantum").to_string().contains("quantum"));
    }

    #[test]
    fn a_second_service_under_a_taken_name_is_ignored_and_other_pools_unseen() {
        let mut live = Live::new("lab");
        let a = good();
        let up = |r: ResolvedService| ServiceEvent::ServiceResolved(Box::new(r));
        assert_eq!(live.handle(up(resolved_of(&a))), Some(Discovered::Up(a.clone())));
        // The same again (a re-announcement) is no news.
        assert_eq!(live.handle(up(resolved_of(&a))), None);
        let b = Announcement { port: 7421, ..a.clone() };
        assert_eq!(live.handle(up(resolved_of(&b))), None);
        assert_eq!(live.map[&a.name].port, 7420);
        let other = Announcement { name: "elsewhere".into(), pool: "default".into(), ..a.clone() };
        assert_eq!(live.handle(up(resolved_of(&other))), None);
        let full = resolved_of(&a).fullname;
        assert_eq!(
            live.handle(ServiceEvent::ServiceRemoved(SERVER_TYPE.into(), full)),
            Some(Discovered::Down(a.name.clone()))
        );
        // Once the first is gone, the name is free again.
        assert_eq!(live.handle(up(resolved_of(&b))), Some(Discovered::Up(b)));
    }
}
