//! `voxwarp bench composite`, under `mpirun -n N`: sort-last render and composite time per
//! frame, bytes sent and peak memory per rank (a build with `--features mpi`).

use super::common::SceneArgs;
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Frame sizes WxH, comma-separated.
    #[arg(long, default_value = "640x360,1920x1080")]
    pub sizes: String,
    /// Timed frames per size, after one untimed.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub frames: u32,
    /// The rank count the runs are labelled with (default: the job's size).
    #[arg(long)]
    pub ranks_label: Option<u32>,
    /// Compositing methods, comma-separated: direct-send, binary-swap.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "direct-send,binary-swap")]
    pub compositing: Vec<super::common::Compositing>,
    /// Depth heuristic of the frames.
    #[arg(long, default_value = "entry")]
    pub heuristic: super::common::HeuristicArg,
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// What renders each rank's brick: cpu (SIMD packets, --simd, --no-skip) or reference.
    #[command(flatten)]
    pub backend: super::common::BackendArgs,
}

pub fn run(a: Args) -> Result<()> {
    #[cfg(feature = "mpi")]
    return crate::mpi_job::bench::run(&a);
    #[cfg(not(feature = "mpi"))]
    {
        let _ = a;
        anyhow::bail!(
            "bench composite: this voxwarp was built without MPI (cargo build --release -p app --features mpi)"
        )
    }
}
