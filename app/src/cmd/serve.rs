//! `voxwarp serve`: the render server.

use super::common::{BackendArgs, RayArgs};
use anyhow::{Context, Result};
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
    #[command(flatten)]
    pub backend: BackendArgs,
    #[command(flatten)]
    pub ray: RayArgs,
}

pub fn run(a: Args) -> Result<()> {
    let kind = a.backend.kind()?;
    let settings = a.ray.settings()?;
    // Fail early on a bad default scene rather than on the first client.
    render_backend::io::load(&a.volume[0], &Default::default()).with_context(|| format!("--volume {}", a.volume[0]))?;
    render_backend::TransferFunction::from_spec(&a.tf)?;
    let catalog = Arc::new(VolumeCatalog::new(a.volume.clone(), a.data_dir.clone(), a.tf.clone(), settings, kind));
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let cfg = ServerConfig { bind: a.bind, token: a.token.clone(), ..ServerConfig::default() };
        let server = Server::start(cfg, catalog).await?;
        println!("voxwarp serve: listening on {} (volumes: {})", server.local_addr(), a.volume.join(", "));
        tokio::signal::ctrl_c().await?;
        println!("shutting down");
        server.shutdown().await;
        Ok(())
    })
}
