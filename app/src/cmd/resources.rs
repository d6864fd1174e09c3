//! `voxwarp servers` and `voxwarp manager`: finding render servers, and pairing clients with them.

use super::serve::shutdown_signal;
use anyhow::{Context, Result};
use net::discovery::{self, Announcement, Announcer, Browser};
use net::manager::{Manager, ManagerConfig};
use serde::Serialize;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

#[derive(clap::Args)]
pub struct ServersArgs {
    /// How long to listen for announcements, in seconds.
    #[arg(long, default_value_t = 2.0)]
    pub wait: f64,
    /// The discovery pool to list.
    #[arg(long, default_value = discovery::DEFAULT_POOL)]
    pub pool: String,
    /// JSON instead of the table: to standard output, or to the file named.
    #[arg(long, num_args = 0..=1, default_missing_value = "-")]
    pub json: Option<PathBuf>,
}

/// One line of `servers --json`.
#[derive(Serialize)]
struct Listed {
    name: String,
    addr: String,
    port: u16,
    backend: String,
    ranks: Option<u32>,
    volumes: Vec<String>,
    more_volumes: u32,
    token: bool,
    tls: bool,
    max_clients: Option<u32>,
}

impl From<Announcement> for Listed {
    fn from(a: Announcement) -> Self {
        Listed {
            name: a.name,
            addr: a.addr.to_string(),
            port: a.port,
            backend: a.backend,
            ranks: a.ranks,
            volumes: a.volumes,
            more_volumes: a.more_volumes,
            token: a.token,
            tls: a.tls,
            max_clients: a.max_clients,
        }
    }
}

#[derive(Serialize)]
struct ServersReport {
    pool: String,
    servers: Vec<Listed>,
    managers: Vec<Listed>,
}

fn wait_duration(s: f64, flag: &str) -> Result<Duration> {
    anyhow::ensure!(s.is_finite() && (0.0..=600.0).contains(&s), "{flag} {s}: must be 0 to 600 seconds");
    Ok(Duration::from_secs_f64(s))
}

pub fn servers(a: ServersArgs) -> Result<()> {
    let wait = wait_duration(a.wait, "--wait")?;
    // Both types at once: each browser listens for the whole wait.
    let (servers, managers) = std::thread::scope(|s| {
        let m = s.spawn(|| Browser::collect(discovery::MANAGER_TYPE, &a.pool, wait));
        let v = Browser::collect(discovery::SERVER_TYPE, &a.pool, wait);
        (v, m.join().expect("the browser thread"))
    });
    let report = ServersReport {
        pool: a.pool.clone(),
        servers: servers.context("mDNS")?.into_iter().map(Listed::from).collect(),
        managers: managers.context("mDNS")?.into_iter().map(Listed::from).collect(),
    };
    match &a.json {
        Some(p) if p.as_os_str() == "-" => println!("{}", serde_json::to_string_pretty(&report)?),
        Some(p) => crate::output::write_json(p, &serde_json::to_value(&report)?)?,
        None => print_table(&report),
    }
    Ok(())
}

fn print_table(r: &ServersReport) {
    if r.servers.is_empty() && r.managers.is_empty() {
        println!("no voxwarp servers or managers in pool '{}' answered", r.pool);
        return;
    }
    println!("| name | address | backend | clients | token | tls | volumes |");
    println!("|---|---|---|---|---|---|---|");
    for s in r.servers.iter().chain(&r.managers) {
        let yes = |b: bool| if b { "yes" } else { "no" };
        let mut vols = s.volumes.join(", ");
        if s.more_volumes > 0 {
            vols.push_str(&format!(" (+{})", s.more_volumes));
        }
        let backend = match s.ranks {
            Some(r) => format!("{} ×{r}", s.backend),
            None => s.backend.clone(),
        };
        let clients = s.max_clients.map_or("-".into(), |m| format!("≤ {m}"));
        println!(
            "| {} | {}:{} | {backend} | {clients} | {} | {} | {vols} |",
            s.name,
            s.addr,
            s.port,
            yes(s.token),
            yes(s.tls)
        );
    }
}

#[derive(clap::Args)]
pub struct ManagerArgs {
    /// Address clients connect to (`view --connect manager:ADDR`).
    #[arg(long, default_value = "127.0.0.1:7430")]
    pub bind: SocketAddr,
    /// A server to manage besides those found on mDNS (repeatable).
    #[arg(long)]
    pub server: Vec<SocketAddr>,
    /// The discovery pool whose servers are managed, and in which the manager announces itself.
    #[arg(long, default_value = discovery::DEFAULT_POOL)]
    pub pool: String,
    /// Neither browse nor announce on mDNS: manage the --server list only.
    #[arg(long)]
    pub no_mdns: bool,
    /// How often each server is asked for its status (a health check), in milliseconds.
    #[arg(long, default_value_t = 250, value_parser = clap::value_parser!(u64).range(20..=60_000))]
    pub poll_ms: u64,
    /// Clients that may wait at once; one more is refused with a message.
    #[arg(long, default_value_t = 1024, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub max_waiting: u64,
    /// The name `voxwarp servers` shows (default: voxwarp-manager@HOST:PORT).
    #[arg(long)]
    pub name: Option<String>,
}

pub fn manager(a: ManagerArgs) -> Result<()> {
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let cfg = ManagerConfig {
            bind: a.bind,
            servers: a.server.clone(),
            pool: (!a.no_mdns).then(|| a.pool.clone()),
            poll: Duration::from_millis(a.poll_ms),
            max_waiting: a.max_waiting as usize,
            ..ManagerConfig::default()
        };
        let m = Manager::start(cfg).await?;
        let addr = m.local_addr();
        println!("voxwarp manager: listening on {addr} (pool {})", a.pool);
        let _announcer = if a.no_mdns {
            None
        } else {
            let me = Announcement {
                name: a
                    .name
                    .clone()
                    .unwrap_or_else(|| format!("voxwarp-manager@{}:{}", discovery::host_name(), addr.port())),
                addr: addr.ip(),
                port: addr.port(),
                backend: "manager".into(),
                ranks: None,
                volumes: Vec::new(),
                more_volumes: 0,
                token: false,
                tls: false,
                max_clients: None,
                pool: a.pool.clone(),
            };
            Announcer::start(discovery::MANAGER_TYPE, &me).inspect_err(|e| tracing::warn!("not announced: {e}")).ok()
        };
        shutdown_signal().await?;
        println!("shutting down");
        m.shutdown().await;
        Ok(())
    })
}

/// What `view --connect` names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Connect {
    Addr(String),
    Manager(String),
    /// A manager found on mDNS, or else a server that offers the scene.
    Auto,
}

impl std::str::FromStr for Connect {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "" => Err("--connect needs ADDR, manager:ADDR or auto".into()),
            "auto" => Ok(Connect::Auto),
            _ => match s.strip_prefix("manager:") {
                Some("") => Err("manager: needs an address, e.g. manager:127.0.0.1:7430".into()),
                Some(m) => Ok(Connect::Manager(m.into())),
                None => Ok(Connect::Addr(s.into())),
            },
        }
    }
}

fn resolve(addr: &str) -> Result<SocketAddr> {
    use std::net::ToSocketAddrs;
    addr.to_socket_addrs()
        .with_context(|| format!("--connect {addr}"))?
        .next()
        .with_context(|| format!("--connect {addr}: no address"))
}

/// Turns `--connect` into an endpoint; `auto` browses mDNS for up to `wait`.
pub fn endpoint(
    c: &Connect,
    pool: &str,
    scene: Option<&str>,
    backend: Option<&str>,
    wait: Duration,
) -> Result<net::client::Endpoint> {
    use net::client::Endpoint;
    let backend = backend.map(String::from);
    Ok(match c {
        Connect::Addr(a) => Endpoint::Server(resolve(a)?),
        Connect::Manager(a) => Endpoint::Manager { addr: resolve(a)?, backend },
        Connect::Auto => {
            // A manager first: it queues and balances. Both browsers listen at once, so a
            // server is not found a wait later than it could be.
            let want_server = |s: &Announcement| {
                scene.is_none_or(|v| s.volumes.iter().any(|x| x == v))
                    && backend.as_deref().is_none_or(|b| s.backend == b)
            };
            let (mgr, srv) = std::thread::scope(|t| {
                let m = t.spawn(|| Browser::first(discovery::MANAGER_TYPE, pool, wait, |_| true));
                let s = Browser::first(discovery::SERVER_TYPE, pool, wait, want_server);
                (m.join().expect("the browser thread"), s)
            });
            match (mgr.context("mDNS")?, srv.context("mDNS")?) {
                (Some(m), _) => {
                    println!("voxwarp view: found manager {} at {}", m.name, m.socket_addr());
                    Endpoint::Manager { addr: m.socket_addr(), backend }
                }
                (None, Some(s)) => {
                    println!("voxwarp view: found server {} at {}", s.name, s.socket_addr());
                    Endpoint::Server(s.socket_addr())
                }
                (None, None) => anyhow::bail!(
                    "--connect auto: no voxwarp manager or server{} in pool '{pool}' answered on mDNS within {:.1} s; \
                     start `voxwarp serve`, or name one with --connect ADDR",
                    scene.map(|s| format!(" offering {s}")).unwrap_or_default(),
                    wait.as_secs_f64()
                ),
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn connect_targets_parse_and_empty_ones_are_refused() {
        assert_eq!("auto".parse::<Connect>(), Ok(Connect::Auto));
        assert_eq!("manager:h:7430".parse::<Connect>(), Ok(Connect::Manager("h:7430".into())));
        assert_eq!("127.0.0.1:7420".parse::<Connect>(), Ok(Connect::Addr("127.0.0.1:7420".into())));
        assert!("manager:".parse::<Connect>().is_err());
        assert!("".parse::<Connect>().is_err());
    }
}
