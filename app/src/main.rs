//! `voxwarp`: one binary for rendering, serving, viewing, benchmarks and evaluations.

mod cmd;
mod machine;
#[cfg(feature = "mpi")]
mod mpi_job;
mod output;
mod plot;
mod priority;
mod viewer;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "voxwarp",
    version,
    about = "Latency-hiding remote volume rendering for VR: 2.5D frames, reprojected every vsync"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: an in-process server and the display client on loopback, with simulated latency.
    Demo(cmd::demo::DemoArgs),
    /// The display client against a running `voxwarp serve`.
    View(cmd::demo::ViewArgs),
    /// Render one 2.5D frame: a color PNG, a depth PNG and JSON stats.
    Render(cmd::render::Args),
    /// The render server: renders 2.5D frame pairs for clients over TCP.
    Serve(cmd::serve::Args),
    /// Lists the render servers and managers announced on mDNS.
    Servers(cmd::resources::ServersArgs),
    /// The resource manager: pairs clients with free servers, and queues them when none is.
    Manager(cmd::resources::ManagerArgs),
    /// Benchmarks that print figures.
    #[command(subcommand)]
    Bench(cmd::bench::Bench),
    /// Evaluations: speed against error.
    #[command(subcommand)]
    Eval(cmd::eval::Eval),
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Command::Demo(a) => cmd::demo::demo(a),
        Command::View(a) => cmd::demo::view(a),
        Command::Render(a) => cmd::render::run(a),
        Command::Serve(a) => cmd::serve::run(a),
        Command::Servers(a) => cmd::resources::servers(a),
        Command::Manager(a) => cmd::resources::manager(a),
        Command::Eval(e) => cmd::eval::run(e),
        Command::Bench(b) => cmd::bench::run(b),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
