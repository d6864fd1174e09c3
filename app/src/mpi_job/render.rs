//! `voxwarp render --mpi` under `mpirun -n N`: one frame, sort-last (see the module above).
//!
//! A rank that fails ends the job with its reason ([`super::run_or_abort`]).

use super::{Bricked, ROOT};
use crate::cmd::render::Args;
use anyhow::Result;
use mpi::traits::*;
use render_backend::sortlast;

pub fn run(a: &Args) -> Result<()> {
    super::run_or_abort(|world| frame(a, world))
}

fn frame(a: &Args, world: &mpi::topology::SimpleCommunicator) -> Result<()> {
    let (rank, n) = (world.rank() as usize, world.size() as usize);
    let mut settings = a.ray.settings()?;
    settings.heuristic = a.ray.heuristic.resolve(&a.scene.tf).0;
    sortlast::check_settings(&settings)?;
    let (b, tf) = Bricked::open_scene(world, &a.scene.volume, &a.scene.tf, a.scene.max_volume_mb, &settings)?;
    let lut = settings.lut(&tf);
    let caster = b.caster(&lut, &settings);
    let camera = crate::cmd::render::camera(a, b.geometry.bounding_radius());
    if rank != ROOT as usize {
        let _ = super::worker_frame(world, &caster, &camera);
        world.barrier();
        return Ok(());
    }
    // A rank that fails aborts the job, so rank 0 may wait as long as the frame takes.
    let c = super::root_frame(world, &b, &caster, &camera, &settings, std::time::Duration::MAX)?;
    world.barrier();
    let frame = &c.out.frame;
    crate::output::write_rgba_png(&a.out, frame.width, frame.height, &frame.color)?;
    if let Some(p) = &a.depth_out {
        crate::output::write_depth_png(p, frame)?;
    }
    let stats = serde_json::json!({
        "width": frame.width,
        "height": frame.height,
        "backend": "reference",
        "mpi": {"ranks": n, "read_ms": b.read_ms, "render_ms_rank0": c.render_ms, "composite_ms": c.composite_ms,
                "ask_rounds": c.rounds, "bytes_received_per_rank": c.bytes_received,
                "bricks": b.tree.bricks.iter().map(|b| b.owned.clone()).collect::<Vec<_>>()},
        "covered_fraction": c.out.stats.covered_fraction(frame.pixel_count()),
        "heuristic": settings.heuristic.name(),
        "tf": tf.name,
        "dims": b.tree.dims,
        "machine": crate::machine::machine(),
        "version": crate::machine::VERSION,
    });
    if let Some(p) = &a.json {
        crate::output::write_json(p, &stats)?;
    }
    tracing::info!(
        "rendered over {n} ranks: render {:.1} ms (rank 0), composite {:.1} ms, {} ask rounds -> {}",
        c.render_ms,
        c.composite_ms,
        c.rounds,
        a.out.display()
    );
    Ok(())
}
