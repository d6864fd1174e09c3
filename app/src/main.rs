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
    let cli = Cli::parse();
    // A sort-last rank's memory is bounded by the bricks it holds (issue 16), and heap kept
    // for reuse counts against it: MPI jobs keep glibc's defaults.
    let mpi_job = match &cli.command {
        Command::Render(a) => a.mpi,
        Command::Serve(a) => a.mpi,
        Command::Bench(b) => matches!(b, cmd::bench::Bench::Composite(_)),
        _ => false,
    };
    if !mpi_job {
        keep_frame_memory();
    }
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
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

/// Frames are allocated per render and dropped once sent, tens of MB each at 1080p (a layered
/// frame's planes: 12 MB a layer). glibc serves blocks over its adaptive mmap threshold with
/// fresh mappings and trims freed ones from the heap top, so each such frame faulted its pages
/// in again: 25 000 page faults a 4-layer frame, 40 % of its time (`perf stat`). Blocks up to
/// 32 MB (glibc's largest threshold) now come from the heap and are reused; a larger block (a
/// volume) is still mapped.
fn keep_frame_memory() {
    #[cfg(target_env = "gnu")]
    // SAFETY: mallopt only sets allocator parameters; called before any thread is started.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
    }
}
