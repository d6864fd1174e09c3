//! `voxwarp render`: one 2.5D frame to PNGs and JSON.

use super::common::{with_threads, BackendArgs, RayArgs, SceneArgs};
use crate::{machine, output};
use anyhow::{bail, Result};
use render_backend::Renderer;
use reprojection::{Camera, Viewport};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub scene: SceneArgs,
    #[command(flatten)]
    pub ray: RayArgs,
    #[arg(long, default_value_t = 960)]
    pub width: u32,
    #[arg(long, default_value_t = 540)]
    pub height: u32,
    /// Orbit angle about the volume's y axis, in degrees.
    #[arg(long, default_value_t = 30.0, allow_negative_numbers = true)]
    pub yaw: f64,
    /// Elevation, in degrees.
    #[arg(long, default_value_t = 20.0, allow_negative_numbers = true)]
    pub pitch: f64,
    /// Roll about the view axis, in degrees.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub roll: f64,
    /// Camera distance as a multiple of the "view all" distance (the bounding sphere fills the view at 1).
    #[arg(long, default_value_t = 1.0)]
    pub distance: f64,
    /// Vertical field of view in degrees.
    #[arg(long, default_value_t = 45.0)]
    pub fovy: f64,
    #[command(flatten)]
    pub backend: BackendArgs,
    /// Color PNG (premultiplied color over black).
    #[arg(long)]
    pub out: PathBuf,
    /// Depth PNG: near is bright, holes are black.
    #[arg(long)]
    pub depth_out: Option<PathBuf>,
    /// Stats JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Sort-last over MPI, under `mpirun -n N`: each rank renders one brick of a k-d tree
    /// (--backend cpu or reference), the ranks composite (--compositing) and rank 0 writes the
    /// outputs (a build with `--features mpi`).
    #[arg(long)]
    pub mpi: bool,
    /// How the ranks composite (with --mpi). Direct send by default: on the 2-core VM it
    /// composited 1080p over 4 ranks in about a fifth of binary swap's time, at about the same
    /// peak memory a rank (README, "Sort-last compositing").
    #[arg(long, value_enum, default_value_t)]
    pub compositing: super::common::Compositing,
}

/// The frame's camera for these arguments.
pub fn camera(a: &Args, radius: f64) -> Camera {
    Camera::orbit(radius, a.yaw, a.pitch, a.roll, a.distance, a.fovy, Viewport::new(a.width, a.height))
}

pub fn run(a: Args) -> Result<()> {
    if a.width == 0 || a.height == 0 || a.width > 16384 || a.height > 16384 {
        bail!("--width and --height must be 1..=16384, got {}x{}", a.width, a.height);
    }
    if !(a.distance > 0.0 && a.distance.is_finite()) || !(a.fovy > 1.0 && a.fovy < 179.0) {
        bail!("--distance must be positive and --fovy in (1, 179) degrees");
    }
    if a.mpi {
        #[cfg(feature = "mpi")]
        return crate::mpi_job::render::run(&a);
        #[cfg(not(feature = "mpi"))]
        bail!("--mpi: this voxwarp was built without MPI (cargo build --release -p app --features mpi)");
    }
    let kind = a.backend.kind()?;
    let mut settings = a.ray.settings()?;
    let (vol, tf) = a.scene.load()?;
    let (heuristic, heuristic_why) = a.ray.heuristic.resolve(&a.scene.tf);
    settings.heuristic = heuristic;
    let vol = std::sync::Arc::new(vol);
    let camera = camera(&a, vol.bounding_radius());
    let renderer = Renderer::new(vol.clone(), &tf, settings.clone(), kind)?;
    let start = Instant::now();
    let out = with_threads(a.backend.threads, || renderer.render(&camera))??;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    let frame = &out.frame;
    output::write_rgba_png(&a.out, frame.width, frame.height, &frame.color)?;
    if let Some(p) = &a.depth_out {
        output::write_depth_png(p, frame)?;
    }
    let stats = json!({
        "width": frame.width,
        "height": frame.height,
        "backend": renderer.backend_name(),
        "simd": renderer.simd_name(),
        "ms": ms,
        "covered_fraction": out.stats.covered_fraction(frame.pixel_count()),
        "depth_range": [frame.depth_range.near, frame.depth_range.far],
        "depth_bits": frame.depth.precision().bits(),
        "layers": frame.layers.len().max(1),
        "choices": {
            "depth": out.depth_choice,
            "preintegrated": settings.preintegrated,
            "layers_asked": settings.layers.to_string(),
            "layers": out.layer_choice,
            "heuristic": heuristic_why,
        },
        "heuristic": settings.heuristic.name(),
        "gradient": settings.shading.map(|_| settings.gradient.name()),
        "holes_fraction": out.stats.holes_fraction(),
        "samples": out.stats.samples,
        "volume": vol.name,
        "dims": vol.dims,
        "tf": tf.name,
        "machine": machine::machine(),
        "version": machine::VERSION,
    });
    if let Some(p) = &a.json {
        output::write_json(p, &stats)?;
    }
    tracing::info!(
        "rendered {} ({}x{}) in {ms:.1} ms, {:.1}% covered, depth range [{:.4}, {:.4}] -> {}",
        vol.name,
        frame.width,
        frame.height,
        100.0 * out.stats.covered_fraction(frame.pixel_count()),
        frame.depth_range.near,
        frame.depth_range.far,
        a.out.display()
    );
    Ok(())
}
