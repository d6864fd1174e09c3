//! `voxwarp render --mpi` under `mpirun -n N`: one frame, sort-last (see the module above).
//!
//! A rank that fails ends the job with its reason ([`super::run_or_abort`]).

use super::{Bricked, Phases, ROOT};
use crate::cmd::common::Compositing;
use crate::cmd::render::Args;
use anyhow::Result;
use mpi::traits::*;
use render_backend::sortlast;
use std::time::Duration;

pub fn run(a: &Args) -> Result<()> {
    super::run_or_abort(|world| frame(a, world))
}

fn frame(a: &Args, world: &mpi::topology::SimpleCommunicator) -> Result<()> {
    let (rank, n) = (world.rank() as usize, world.size() as usize);
    let mut settings = a.ray.settings()?;
    settings.heuristic = a.ray.heuristic.resolve(&a.scene.tf).0;
    sortlast::check_settings(&settings)?;
    let backend = super::BrickBackend::from_args(&a.backend)?;
    let (b, tf) = Bricked::open_scene(world, &a.scene.volume, &a.scene.tf, a.scene.max_volume_mb, &settings)?;
    let b = b.with_backend(backend);
    let lut = settings.lut(&tf);
    let caster = b.caster(&lut, &settings);
    let camera = crate::cmd::render::camera(a, b.geometry.bounding_radius());
    if a.compositing == Compositing::BinarySwap {
        // A rank that fails aborts the job, so every rank may wait as long as the frame takes.
        let sw = super::swap::swap_frame(world, &b, &*caster, &camera, &settings, Duration::MAX, Phases::Overlapped)?;
        let mut sent = vec![0u64; n];
        let root = world.process_at_rank(ROOT);
        let Some(out) = sw.out else {
            root.gather_into(&sw.bytes_sent);
            return Ok(());
        };
        root.gather_into_root(&sw.bytes_sent, &mut sent[..]);
        let c = super::Composited {
            out,
            render_ms: sw.render_ms,
            composite_ms: sw.composite_ms,
            rounds: 0,
            bytes_received: vec![],
        };
        return write(a, &b, &c, &settings, &tf.name, serde_json::json!({ "bytes_sent_per_rank": sent }));
    }
    if rank != ROOT as usize {
        let _ = super::worker_frame(world, &*caster, &camera, Phases::Overlapped);
        world.barrier();
        return Ok(());
    }
    // A rank that fails aborts the job, so rank 0 may wait as long as the frame takes.
    let c = super::root_frame(world, &b, &*caster, &camera, &settings, Duration::MAX, Phases::Overlapped)?;
    world.barrier();
    let received = serde_json::json!({ "ask_rounds": c.rounds, "bytes_received_per_rank": c.bytes_received });
    write(a, &b, &c, &settings, &tf.name, received)
}

/// Rank 0's outputs: the PNGs and the stats JSON (`extra`: the compositing's own figures).
fn write(
    a: &Args,
    b: &Bricked,
    c: &super::Composited,
    settings: &render_backend::RenderSettings,
    tf: &str,
    extra: serde_json::Value,
) -> Result<()> {
    let n = b.tree.bricks.len();
    let frame = &c.out.frame;
    crate::output::write_rgba_png(&a.out, frame.width, frame.height, &frame.color)?;
    if let Some(p) = &a.depth_out {
        crate::output::write_depth_png(p, frame)?;
    }
    let mut mpi = serde_json::json!({"ranks": n, "compositing": a.compositing.name(), "read_ms": b.read_ms,
        "render_ms_rank0": c.render_ms, "composite_ms": c.composite_ms,
        "bricks": b.tree.bricks.iter().map(|b| b.owned.clone()).collect::<Vec<_>>()});
    if let (Some(m), serde_json::Value::Object(e)) = (mpi.as_object_mut(), extra) {
        m.extend(e);
    }
    let stats = serde_json::json!({
        "width": frame.width,
        "height": frame.height,
        "backend": b.backend.name(),
        "mpi": mpi,
        "covered_fraction": c.out.stats.covered_fraction(frame.pixel_count()),
        "heuristic": settings.heuristic.name(),
        "tf": tf,
        "dims": b.tree.dims,
        "machine": crate::machine::machine(),
        "version": crate::machine::VERSION,
    });
    if let Some(p) = &a.json {
        crate::output::write_json(p, &stats)?;
    }
    tracing::info!(
        "rendered over {n} ranks ({}): render {:.1} ms (rank 0), composite {:.1} ms -> {}",
        a.compositing.name(),
        c.render_ms,
        c.composite_ms,
        a.out.display()
    );
    Ok(())
}
