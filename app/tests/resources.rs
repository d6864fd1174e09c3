//! Discovery and the resource manager, with real processes and real mDNS on this machine.
//!
//! mDNS needs multicast on some interface; `scripts/test.sh` turns it on for loopback
//! (`ip link set lo multicast on`). Each test uses a pool of its own, so servers of other tests
//! running at the same time are not seen.

use net::client::{Client, ClientConfig, Endpoint};
use net::wire::{EyeView, RenderRequest};
use reprojection::{Camera, DepthHeuristic, Eye, Viewport};
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::Duration;

/// Every wait below polls a condition (every 10 ms) and gives up only after this many polls, a
/// guard against a hang that times nothing: how fast the manager hands over is measured by
/// `voxwarp bench manager`, which prints figures.
const POLLS: u32 = 6000;

/// A voxwarp process, killed when dropped.
struct Proc {
    child: Child,
    addr: SocketAddr,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Proc {
    /// Starts `voxwarp ARGS` and waits for its "listening on ADDR" line; stderr goes to `log`.
    fn start(args: &[&str], log: Option<&std::path::Path>) -> Proc {
        let err = match log {
            Some(p) => Stdio::from(std::fs::File::create(p).unwrap()),
            None => Stdio::null(),
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(err)
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let addr = loop {
            let line = lines.next().expect("voxwarp printed its address").unwrap();
            if let Some(rest) = line.split("listening on ").nth(1) {
                break rest.split_whitespace().next().unwrap().parse().unwrap();
            }
        };
        std::thread::spawn(move || lines.for_each(drop));
        Proc { child, addr }
    }

    /// SIGKILL: no goodbye on mDNS, no Bye to anyone.
    fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn pool(test: &str) -> String {
    format!("t{}-{test}", std::process::id())
}

fn serve(pool: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["serve", "--bind", "127.0.0.1:0", "--volume", "builtin:sphere:24", "--tf", "iso"];
    args.extend(["--pool", pool]);
    args.extend(extra);
    Proc::start(&args, None)
}

fn servers_json(pool: &str, wait: &str) -> (serde_json::Value, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["servers", "--pool", pool, "--wait", wait, "--json"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (serde_json::from_slice(&o.stdout).unwrap(), String::from_utf8_lossy(&o.stderr).into_owned())
}

#[test]
fn servers_lists_what_serve_announces_and_connect_auto_finds_it() {
    let pool = pool("auto");
    let srv = serve(&pool, &["--max-clients", "3", "--token", "s3cret", "--name", "lab box"]);
    let (list, _) = servers_json(&pool, "3");
    let s = &list["servers"].as_array().unwrap().iter().find(|s| s["port"] == srv.addr.port()).expect("listed").clone();
    assert_eq!(s["name"], "lab box");
    assert_eq!(s["addr"], "127.0.0.1");
    assert_eq!(s["backend"], "cpu");
    assert_eq!(s["volumes"], serde_json::json!(["builtin:sphere:24"]));
    assert_eq!(
        (s["token"].as_bool(), s["tls"].as_bool(), s["max_clients"].as_u64()),
        (Some(true), Some(false), Some(3))
    );
    // Another pool does not see it.
    let (other, _) = servers_json(&format!("{pool}-other"), "1.5");
    assert!(other["servers"].as_array().unwrap().iter().all(|s| s["port"] != srv.addr.port()));

    // No address typed: the viewer finds the server and gets frames from it.
    let out = tempdir("auto");
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["view", "--connect", "auto", "--pool", &pool, "--token", "s3cret", "--mode", "headless"])
        .args(["--seconds", "1", "--size", "64x48", "--tf", "iso", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains(&format!("found server lab box at {}", srv.addr)), "{stdout}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(report["pairs_received"].as_u64().unwrap() > 0, "{report}");

    // With nothing announced, auto says so and what to do, instead of waiting forever.
    let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
        .args(["view", "--connect", "auto", "--pool", &format!("{pool}-empty"), "--discover-s", "1"])
        .args(["--mode", "headless", "--seconds", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("no voxwarp manager or server") && err.contains("--connect ADDR"), "{err}");
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-resources-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn bad_announcements_are_ignored_with_a_log_line() {
    use mdns_sd::{ServiceDaemon, ServiceInfo};
    let pool = pool("bad");
    let daemon = ServiceDaemon::new().unwrap();
    let twin = ServiceDaemon::new().unwrap();
    let announce = |d: &ServiceDaemon, name: &str, port: u16, txt: &[(&str, &str)]| {
        let mut t = vec![("proto", "1"), ("pool", pool.as_str())];
        t.extend(txt);
        let host = format!("{}.local.", name.replace(' ', "-"));
        let info = ServiceInfo::new(net::discovery::SERVER_TYPE, name, &host, "127.0.0.1", port, &t[..]).unwrap();
        d.register(info).unwrap();
    };
    announce(&daemon, "good one", 7001, &[("backend", "cpu"), ("volumes", "a.raw,b.raw")]);
    announce(&daemon, "quantum", 7002, &[("backend", "quantum")]);
    announce(&daemon, "no backend", 7003, &[]);
    announce(&daemon, "silly count", 7004, &[("backend", "cpu"), ("max_clients", "lots")]);
    announce(&daemon, "port zero", 0, &[("backend", "cpu")]);
    announce(&twin, "twin", 7005, &[("backend", "cpu")]);
    std::thread::sleep(Duration::from_millis(1500));
    // The same name from a second responder elsewhere: mDNS probing (RFC 6762 §9, which
    // mdns-sd does) renames the newcomer, and the first keeps the name. A responder that does
    // not probe, and re-uses a live name, is ignored by the browser (a unit test in
    // net::discovery).
    announce(&daemon, "twin", 7006, &[("backend", "cpu")]);
    let (list, log) = servers_json(&pool, "4");
    let listed = list["servers"].as_array().unwrap();
    let names: Vec<&str> = listed.iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert!(names.len() <= 3 && names[..2] == ["good one", "twin"], "{names:?}\n{log}");
    assert_eq!(listed[1]["port"], 7005);
    if let Some(renamed) = listed.get(2) {
        assert_eq!((renamed["name"].as_str(), renamed["port"].as_u64()), (Some("twin (2)"), Some(7006)));
    }
    for line in [
        "ignored quantum: TXT 'backend' = \"quantum\"",
        "ignored no backend: no 'backend'",
        "ignored silly count: TXT 'max_clients' = \"lots\"",
        "ignored port zero: port 0",
    ] {
        assert!(log.contains(line), "no log line {line:?} in:\n{log}");
    }
    let _ = daemon.shutdown();
    let _ = twin.shutdown();
}

fn mono(ts: u64) -> RenderRequest {
    let vp = Viewport::new(48, 48);
    let c = Camera::orbit(0.87, (ts % 360) as f64, 10.0, 0.0, 1.0, 45.0, vp);
    RenderRequest {
        timestamp_ns: ts,
        request: ts,
        eyes: vec![EyeView { eye: Eye::Left, view: c.view, proj: c.proj, viewport: vp }],
        heuristic: DepthHeuristic::Entry,
        lighting: Default::default(),
        acked: Vec::new(),
        step: None,
    }
}

struct Seat {
    client: Option<Client>,
    /// Pairs received before the client was dropped.
    pairs: u64,
}

impl Seat {
    fn c(&self) -> &Client {
        self.client.as_ref().expect("a live client")
    }
    fn server(&self) -> Option<SocketAddr> {
        *self.c().stats().server.lock().unwrap()
    }
    fn served(&self) -> bool {
        self.server().is_some() && self.c().stats().connected.load(Ordering::Relaxed)
    }
    fn place(&self) -> u32 {
        self.c().stats().queue_position.load(Ordering::Relaxed)
    }
    fn leave(&mut self) {
        self.pairs = self.c().stats().pairs_received.load(Ordering::Relaxed);
        self.client = None;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_manager_assigns_queues_reassigns_and_takes_in_new_servers() {
    let pool = pool("manager");
    let one = ["--max-clients", "1"];
    let mut servers: Vec<Option<Proc>> = (0..3).map(|_| Some(serve(&pool, &one))).collect();
    let log = tempdir("manager").join("manager.log");
    let mgr = Proc::start(&["manager", "--bind", "127.0.0.1:0", "--pool", &pool, "--poll-ms", "100"], Some(&log));
    let endpoint = Endpoint::Manager { addr: mgr.addr, backend: Some("cpu".into()) };
    let cfg = ClientConfig {
        scene: Some("builtin:sphere:24".into()),
        backoff_max: Duration::from_millis(200),
        ..ClientConfig::to(endpoint)
    };
    // Wait for the pool to fill (mDNS takes about a second), then five clients arrive in order.
    let probe = || async {
        let mut n = 0;
        for s in servers.iter().flatten() {
            n += net::manager::probe(s.addr, Duration::from_secs(1)).await.is_ok() as usize;
        }
        n
    };
    assert_eq!(probe().await, 3);
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let mut seats: Vec<Seat> = Vec::new();
    for k in 0..5 {
        seats.push(Seat {
            client: Some(Client::spawn(ClientConfig { name: format!("c{k}"), ..cfg.clone() })),
            pairs: 0,
        });
        tokio::time::sleep(Duration::from_millis(150)).await;
    }
    let ts = std::sync::atomic::AtomicU64::new(1);
    let feed = |seats: &[Seat]| {
        let t = ts.fetch_add(1, Ordering::Relaxed);
        for s in seats.iter().filter(|s| s.client.is_some()) {
            s.c().request(mono(t));
        }
    };
    macro_rules! wait {
        ($what:expr, $cond:expr) => {{
            let mut polls = 0u32;
            loop {
                feed(&seats);
                if $cond {
                    break;
                }
                polls += 1;
                assert!(polls < POLLS, "{} never happened in {POLLS} polls", $what);
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        }};
    }

    // Three servers of one seat each: the first three clients are served, on three servers,
    // and the last two wait in order.
    wait!("three clients served and two queued", {
        seats[..3].iter().all(|s| s.served() && s.c().stats().pairs_received.load(Ordering::Relaxed) > 0)
            && seats[3].place() == 1
            && seats[4].place() == 2
    });
    let mut used: Vec<SocketAddr> = seats[..3].iter().map(|s| s.server().unwrap()).collect();
    used.sort();
    used.dedup();
    assert_eq!(used.len(), 3, "one client per server");

    // Killed mid-session: its client is cut off, told, and queued again behind the others.
    let victim = seats[0].server().unwrap();
    let k = servers.iter().position(|s| s.as_ref().is_some_and(|p| p.addr == victim)).unwrap();
    servers[k].take().unwrap().kill();
    wait!("the victim's client queued again", seats[0].place() == 3);
    let why = seats[0].c().stats().last_error.lock().unwrap().clone().unwrap_or_default();
    assert!(why.contains("queued at place 3") && why.contains("busy"), "{why}");
    let said = std::fs::read_to_string(&log).unwrap();
    assert!(said.contains(&format!("at {victim} left the pool")), "{said}");

    // A new server joins: the first in line gets it, with no restart.
    servers.push(Some(serve(&pool, &one)));
    wait!("the new server used", seats[3].served());
    assert_eq!(seats[3].server(), servers[3].as_ref().map(|p| p.addr));
    assert_eq!((seats[4].place(), seats[0].place()), (1, 2));

    // A client leaves: the next in line is served, and then the last. How fast is a figure of
    // `voxwarp bench manager`, not of this test.
    seats[1].leave();
    wait!("the next served", seats[4].served());
    seats[2].leave();
    wait!("the last served", seats[0].served());
    // No request lost: every client got frames.
    wait!("frames for the last two", [0, 4].iter().all(|&k| seats[k].c().slot().latest().is_some()));
    assert!(seats[1].pairs > 0 && seats[2].pairs > 0);
    assert!(seats[0].c().stats().assignments.load(Ordering::Relaxed) >= 2);
    drop(mgr);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_named_server_that_comes_back_serves_the_queue() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let at = format!("127.0.0.1:{port}");
    let mgr =
        Proc::start(&["manager", "--bind", "127.0.0.1:0", "--no-mdns", "--server", &at, "--poll-ms", "100"], None);
    let client = Client::spawn(ClientConfig {
        backoff_max: Duration::from_millis(200),
        ..ClientConfig::to(Endpoint::Manager { addr: mgr.addr, backend: None })
    });
    let why = || client.stats().last_error.lock().unwrap().clone().unwrap_or_default();
    wait_for(&client, "queued", |c| c.stats().queue_position.load(Ordering::Relaxed) == 1).await;
    assert!(why().contains("no server in the pool offers any volume"), "{}", why());
    // The server starts, dies and comes back on the same address: each time the waiting client
    // is served without a restart of anything.
    for round in 1..=2 {
        let args = ["serve", "--bind", &at, "--volume", "builtin:sphere:24", "--tf", "iso", "--no-announce"];
        let srv = Proc::start(&args, None);
        let pairs = client.stats().pairs_received.load(Ordering::Relaxed);
        wait_for(&client, "served by it", |c| {
            *c.stats().server.lock().unwrap() == Some(srv.addr)
                && c.stats().pairs_received.load(Ordering::Relaxed) > pairs
        })
        .await;
        assert_eq!(client.stats().assignments.load(Ordering::Relaxed), round);
        srv.kill();
        wait_for(&client, "queued again", |c| c.stats().queue_position.load(Ordering::Relaxed) == 1).await;
    }
    // A manager that dies does not take a running session with it.
    let args = ["serve", "--bind", &at, "--volume", "builtin:sphere:24", "--tf", "iso", "--no-announce"];
    let _srv = Proc::start(&args, None);
    wait_for(&client, "served", |c| c.stats().connected.load(Ordering::Relaxed)).await;
    mgr.kill();
    // Let the session notice the manager is gone, then count frames that came after.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let pairs = client.stats().pairs_received.load(Ordering::Relaxed);
    wait_for(&client, "frames after the manager died", |c| {
        c.stats().pairs_received.load(Ordering::Relaxed) > pairs + 5
    })
    .await;
    assert_eq!(client.stats().connects.load(Ordering::Relaxed), 3, "the session never dropped");
}

/// Keeps `c` asking for frames until `f` holds.
async fn wait_for(c: &Client, what: &str, f: impl Fn(&Client) -> bool) {
    let mut polls = 0u32;
    while !f(c) {
        polls += 1;
        assert!(polls < POLLS, "{what} never happened in {POLLS} polls");
        // The client's clock: timestamps keep rising across sessions, as a display's do.
        c.request(mono(c.now_ns()));
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[test]
fn connect_auto_prefers_a_manager_and_servers_lists_it() {
    let pool = pool("auto-manager");
    let srv = serve(&pool, &[]);
    let mgr = Proc::start(&["manager", "--bind", "127.0.0.1:0", "--pool", &pool, "--name", "front desk"], None);
    let (list, _) = servers_json(&pool, "3");
    assert_eq!(list["managers"][0]["name"], "front desk");
    assert_eq!(list["managers"][0]["port"], mgr.addr.port());
    assert_eq!(list["managers"][0]["backend"], "manager");
    assert_eq!(list["servers"][0]["port"], srv.addr.port());
    let out = tempdir("auto-manager");
    for connect in ["auto".to_string(), format!("manager:{}", mgr.addr)] {
        let o = Command::new(env!("CARGO_BIN_EXE_voxwarp"))
            .args([
                "view",
                "--connect",
                &connect,
                "--pool",
                &pool,
                "--scene",
                "builtin:sphere:24",
                "--mode",
                "headless",
            ])
            .args(["--seconds", "1", "--size", "64x48", "--tf", "iso", "--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{stdout}{}", String::from_utf8_lossy(&o.stderr));
        if connect == "auto" {
            assert!(stdout.contains(&format!("found manager front desk at {}", mgr.addr)), "{stdout}");
        }
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
        assert!(report["pairs_received"].as_u64().unwrap() > 0, "{connect}: {report}");
    }
}

/// A server that hangs (SIGSTOP: its connections stay open, so the client's session does not
/// fail by itself) leaves the pool after three unanswered polls, and the manager tells its
/// client, which asks again and waits.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_manager_tells_the_client_of_a_server_that_hangs() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let at = format!("127.0.0.1:{port}");
    let srv =
        Proc::start(&["serve", "--bind", &at, "--volume", "builtin:sphere:24", "--tf", "iso", "--no-announce"], None);
    let mgr =
        Proc::start(&["manager", "--bind", "127.0.0.1:0", "--no-mdns", "--server", &at, "--poll-ms", "100"], None);
    let client = Client::spawn(ClientConfig {
        backoff_max: Duration::from_millis(200),
        ..ClientConfig::to(Endpoint::Manager { addr: mgr.addr, backend: None })
    });
    wait_for(&client, "served", |c| c.stats().pairs_received.load(Ordering::Relaxed) > 0).await;
    let pid = srv.child.id().to_string();
    assert!(Command::new("kill").args(["-STOP", &pid]).status().unwrap().success());
    wait_for(&client, "told", |c| c.stats().servers_lost.load(Ordering::Relaxed) == 1).await;
    wait_for(&client, "queued again", |c| c.stats().queue_position.load(Ordering::Relaxed) == 1).await;
    let _ = Command::new("kill").args(["-CONT", &pid]).status();
    // Back, it answers the polls again and serves its client anew.
    wait_for(&client, "served again", |c| {
        c.stats().assignments.load(Ordering::Relaxed) == 2 && c.stats().connected.load(Ordering::Relaxed)
    })
    .await;
    drop((srv, mgr));
}
