//! `voxwarp serve`: the render server.

use super::common::{BackendArg, BackendArgs, RayArgs};
use anyhow::{Context, Result};
use net::discovery::{self, Announcement, Announcer};
use net::server::{Server, ServerConfig};
use render_backend::catalog::VolumeCatalog;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(clap::Args)]
pub struct Args {
    /// Address to listen on. Binding anything but a loopback address requires --token.
    #[arg(long, default_value = "127.0.0.1:7420")]
    pub bind: SocketAddr,
    /// Volumes clients may select (repeatable); the first is the default scene.
    #[arg(long, default_value = "builtin:marschner-lobb")]
    pub volume: Vec<String>,
    /// A folder whose files clients may also select by relative path (no '..', no absolute
    /// paths, no links out of it).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Default transfer function for new clients.
    #[arg(long, default_value = "ramp")]
    pub tf: String,
    /// Shared secret clients must present; compared in constant time. Required off loopback.
    #[arg(long)]
    pub token: Option<String>,
    /// TLS certificate chain (PEM); with --tls-key, sessions use TLS. Required off loopback.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Largest voxel payload a volume may have, in MiB (default: what the cpu backend takes).
    #[arg(long, default_value_t = (render_backend::cpu::MAX_VOXEL_BYTES >> 20) as u64)]
    pub max_volume_mb: u64,
    /// Voxel bytes the scene cache keeps, in MiB; the least recently used volume goes first.
    #[arg(long, default_value_t = 4096)]
    pub cache_mb: u64,
    /// Colour on the wire: snap (lossless), raw, or jpeg[:Q] (lossy, quality 1..=100, default
    /// 85; the alpha plane, depth and normals stay lossless).
    #[arg(long, default_value = "snap", value_parser = super::common::parse_color_codec)]
    pub color_codec: super::common::ColorArg,
    /// Sessions served at once; one more is refused with a message (a manager queues them).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub max_clients: u32,
    /// The name clients and `voxwarp servers` see (default: voxwarp@HOST:PORT).
    #[arg(long)]
    pub name: Option<String>,
    /// The discovery pool this server announces itself in on mDNS.
    #[arg(long, default_value = discovery::DEFAULT_POOL)]
    pub pool: String,
    /// Do not announce this server on mDNS.
    #[arg(long)]
    pub no_announce: bool,
    /// Sort-last over MPI, under `mpirun -n N`: rank 0 serves, every rank renders its brick of
    /// each frame (a build with `--features mpi`). One volume; a file's bricks are read alone.
    #[arg(long)]
    pub mpi: bool,
    /// With --mpi: how long rank 0 waits on another rank's part of a frame before it reports
    /// that rank lost and refuses further frames, in seconds.
    #[arg(long, default_value_t = 30.0, value_parser = super::common::positive_seconds)]
    pub rank_timeout: f64,
    /// With --mpi: how the ranks composite each eye. Direct send by default: rank 0 hears from
    /// every rank itself, so a rank that dies is the one named to the clients (under binary
    /// swap rank 0 waits on its partners, which may be waiting on the dead one).
    #[arg(long, value_enum, default_value_t)]
    pub compositing: super::common::Compositing,
    #[command(flatten)]
    pub backend: BackendArgs,
    #[command(flatten)]
    pub ray: RayArgs,
    #[command(flatten)]
    pub rate: super::common::RateArgs,
}

pub fn run(a: Args) -> Result<()> {
    if a.mpi {
        #[cfg(feature = "mpi")]
        return crate::mpi_job::serve::run(a);
        #[cfg(not(feature = "mpi"))]
        anyhow::bail!("--mpi: this voxwarp was built without MPI (cargo build --release -p app --features mpi)");
    }
    let kind = a.backend.kind()?;
    let settings = a.ray.settings()?;
    let load = render_backend::io::LoadOptions { max_bytes: a.max_volume_mb.saturating_mul(1 << 20), confine: None };
    // Fail early on a bad default scene rather than on the first client.
    let first = render_backend::io::load(&a.volume[0], &load).with_context(|| format!("--volume {}", a.volume[0]))?;
    render_backend::TransferFunction::for_volume(&a.tf, &first)?;
    drop(first);
    let mut catalog = VolumeCatalog::new(a.volume.clone(), a.data_dir.clone(), a.tf.clone(), settings, kind);
    catalog.load = load;
    catalog.cache_bytes = a.cache_mb.saturating_mul(1 << 20);
    let backend = match a.backend.backend {
        BackendArg::Gpu => "gpu",
        BackendArg::Cpu | BackendArg::Reference => "cpu",
    };
    serve(&a, Arc::new(catalog), Offer { backend, ranks: None, farewell: None })
}

/// What a server offers beyond its scenes, and what it tells clients when a signal stops it.
pub struct Offer {
    pub backend: &'static str,
    /// MPI ranks, for `mpi`.
    pub ranks: Option<u32>,
    /// Said to every client on SIGTERM or Ctrl-C; `None` ends sessions quietly.
    pub farewell: Option<String>,
}

/// Listens, announces, and serves `catalog` until SIGTERM or Ctrl-C.
pub fn serve(a: &Args, catalog: Arc<dyn net::server::Catalog>, offer: Offer) -> Result<()> {
    let Offer { backend, ranks, farewell } = offer;
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let scenes = net::server::Catalog::scenes(catalog.as_ref());
        let cfg = ServerConfig {
            bind: a.bind,
            token: a.token.clone(),
            tls: match (&a.tls_cert, &a.tls_key) {
                (Some(c), Some(k)) => Some(net::tls::TlsServer::from_pem(c, k).context("--tls-cert/--tls-key")?),
                _ => None,
            },
            name: a.name.clone().unwrap_or_default(),
            max_clients: a.max_clients,
            color_codec: a.color_codec.codec,
            backend: backend.into(),
            rate: a.rate.config(a.color_codec)?,
            ..ServerConfig::default()
        };
        let server = Server::start(cfg, catalog).await?;
        let addr = server.local_addr();
        let name = server.name().to_string();
        println!("voxwarp serve: listening on {addr} (volumes: {})", a.volume.join(", "));
        let announcement = Announcement {
            name,
            addr: addr.ip(),
            port: addr.port(),
            backend: backend.into(),
            ranks,
            volumes: scenes,
            more_volumes: 0,
            token: a.token.is_some(),
            tls: a.tls_cert.is_some(),
            max_clients: Some(a.max_clients),
            pool: a.pool.clone(),
        };
        // Discovery is a convenience: a server that cannot announce still serves.
        let _announcer = if a.no_announce {
            None
        } else {
            Announcer::start(discovery::SERVER_TYPE, &announcement)
                .inspect_err(|e| tracing::warn!("not announced: {e}"))
                .ok()
        };
        shutdown_signal().await?;
        println!("shutting down");
        match &farewell {
            Some(why) => server.shutdown_because(why).await,
            None => server.shutdown().await,
        }
        Ok(())
    })
}

/// Ctrl-C or SIGTERM: either ends a server cleanly, so its mDNS goodbye goes out.
pub async fn shutdown_signal() -> std::io::Result<()> {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        r = tokio::signal::ctrl_c() => r,
        _ = term.recv() => Ok(()),
    }
}
