//! `voxwarp render --mpi` under `mpirun -n N`: sort-last over MPI (issue 16, first part).
//!
//! Every rank builds the same k-d tree, reads only its brick (held box: owned box and ghost
//! layer) from the file, and renders its part of every pixel's ray with the reference caster.
//! The parts go to rank 0 by direct send; rank 0 asks the bricks what compositing still needs
//! (early termination, threshold crossings: at most two rounds) and composites in visibility
//! order. A generated builtin is made whole on every rank and cropped (it has no file), and its
//! bricks balance the transfer function's visible cells; a file's bricks balance voxels (the
//! tree would need the whole file's macro cells first).
//!
//! A rank that fails calls MPI_Abort with its reason, which ends the job: the others may be
//! waiting on it, and MPI_Finalize would wait for them.

use crate::cmd::render::Args;
use anyhow::{bail, Context, Result};
use mpi::traits::*;
use render_backend::bricks::{KdTree, Region};
use render_backend::io::{self, LoadOptions};
use render_backend::raycast::Reference;
use render_backend::sortlast::{self, Answers, Ask, Partial, PARTIAL_FLOATS};
use render_backend::{grid::MacroGrid, TransferFunction, Volume};
use std::path::Path;
use std::time::Instant;

const ROOT: i32 = 0;

pub fn run(a: &Args) -> Result<()> {
    let universe = mpi::initialize().context("MPI is initialized already")?;
    let world = universe.world();
    match frame(a, &world) {
        Ok(()) => Ok(()),
        // The others may wait on this rank: MPI_Abort ends the job (MPI_Finalize would wait).
        Err(e) => {
            eprintln!("error: rank {}: {e:#}", world.rank());
            world.abort(2)
        }
    }
}

fn frame(a: &Args, world: &mpi::topology::SimpleCommunicator) -> Result<()> {
    let (rank, n) = (world.rank() as usize, world.size() as usize);
    let mut settings = a.ray.settings()?;
    settings.heuristic = a.ray.heuristic.resolve(&a.scene.tf).0;
    sortlast::check_settings(&settings)?;
    let opts = LoadOptions { max_bytes: a.scene.max_volume_mb.saturating_mul(1 << 20), ..Default::default() };
    let path = Path::new(&a.scene.volume);
    // A file a brick can be read from, or anything else loaded whole.
    let file_dims = io::volume_dims(path, &opts).ok();
    let whole = match file_dims {
        Some(_) => None,
        None => Some(io::load(&a.scene.volume, &opts)?),
    };
    let t0 = Instant::now();
    let (tree, mut data) = match (&whole, file_dims) {
        (Some(v), _) => {
            let tf = TransferFunction::for_volume(&a.scene.tf, v)?;
            let mut grid = MacroGrid::build(v);
            grid.classify(&settings.lut(&tf));
            let tree = KdTree::for_grid(v.dims, &grid, n)?;
            let data = v.crop(&tree.bricks[rank].held)?;
            (tree, data)
        }
        (None, Some(dims)) => {
            let tree = KdTree::build(dims, n, &|r: &Region| r.iter().map(|x| x.len() as u64).product())?;
            let data = io::read_brick(path, &tree.bricks[rank].held, &opts)?;
            (tree, data)
        }
        (None, None) => unreachable!("loaded whole"),
    };
    let brick = tree.bricks[rank].clone();
    // The whole volume's value range, as one node maps it (u8 keeps 0..255; other types
    // span their values): the held boxes cover the volume.
    let [lo, hi] = data.value_range;
    let (mut glo, mut ghi) = (0f32, 0f32);
    world.all_reduce_into(&lo, &mut glo, mpi::collective::SystemOperation::min());
    world.all_reduce_into(&hi, &mut ghi, mpi::collective::SystemOperation::max());
    data.set_value_range([glo, ghi]);
    let read_ms = t0.elapsed().as_secs_f64() * 1e3;
    let geometry = match &whole {
        Some(v) => Volume::geometry_only(v.dims, v.spacing)?,
        None => Volume::geometry_only(tree.dims, data.spacing)?,
    };
    let tf = TransferFunction::for_volume(&a.scene.tf, &data)?;
    let lut = settings.lut(&tf);
    let caster = Reference::brick(&geometry, &data, &brick.owned, &brick.held, &lut, &settings);
    let camera = crate::cmd::render::camera(a, geometry.bounding_radius());

    let t = Instant::now();
    let parts = sortlast::partials(&caster, &camera);
    let render_ms = t.elapsed().as_secs_f64() * 1e3;
    let root = world.process_at_rank(ROOT);
    if rank != ROOT as usize {
        let mut wire = Vec::with_capacity(parts.len() * PARTIAL_FLOATS);
        parts.iter().for_each(|p| p.encode(&mut wire));
        root.send(&wire[..]);
        loop {
            let (flag, _) = root.receive_vec::<f32>();
            if flag.first().is_none_or(|f| *f > 0.5) {
                break;
            }
            let (q, _) = root.receive_vec::<f32>();
            let asked: Vec<Ask> = q.chunks_exact(3).map(|c| (c[0].to_bits(), c[1], c[2])).collect();
            let mut wire = vec![];
            sortlast::answer(&caster, &camera, &asked).iter().for_each(|p| p.encode(&mut wire));
            root.send(&wire[..]);
        }
        world.barrier();
        return Ok(());
    }
    let t = Instant::now();
    let mut all = vec![parts];
    let mut bytes = vec![0u64; n];
    for (r, sent) in bytes.iter_mut().enumerate().skip(1) {
        let (wire, _) = world.process_at_rank(r as i32).receive_vec::<f32>();
        *sent += wire.len() as u64 * 4;
        all.push(wire.chunks_exact(PARTIAL_FLOATS).map(Partial::decode).collect());
    }
    if all.iter().any(|p| p.len() != all[0].len()) {
        bail!("a rank sent parts of another image size");
    }
    let order = tree.front_to_back(sortlast::eye_voxel(&geometry, &camera));
    let mut answers = Answers::default();
    let mut rounds = 0;
    loop {
        let asked = sortlast::missing(&order, &all, &settings, &answers);
        let done = asked.iter().all(|q| q.is_empty()) || rounds >= 4;
        for r in 1..n {
            world.process_at_rank(r as i32).send(&[done as u8 as f32][..]);
        }
        if done {
            break;
        }
        rounds += 1;
        for (r, q) in asked.iter().enumerate().skip(1) {
            let flat: Vec<f32> = q.iter().flat_map(|&(i, a, t)| [f32::from_bits(i), a, t]).collect();
            world.process_at_rank(r as i32).send(&flat[..]);
        }
        answers.insert(0, &asked[0], &sortlast::answer(&caster, &camera, &asked[0]));
        for (r, q) in asked.iter().enumerate().skip(1) {
            let (wire, _) = world.process_at_rank(r as i32).receive_vec::<f32>();
            bytes[r] += wire.len() as u64 * 4;
            let got: Vec<Partial> = wire.chunks_exact(PARTIAL_FLOATS).map(Partial::decode).collect();
            answers.insert(r, q, &got);
        }
    }
    let out = sortlast::composite_frame(&geometry, &camera, &settings, &order, &all, &answers);
    let composite_ms = t.elapsed().as_secs_f64() * 1e3;
    world.barrier();
    let frame = &out.frame;
    crate::output::write_rgba_png(&a.out, frame.width, frame.height, &frame.color)?;
    if let Some(p) = &a.depth_out {
        crate::output::write_depth_png(p, frame)?;
    }
    let stats = serde_json::json!({
        "width": frame.width,
        "height": frame.height,
        "backend": "reference",
        "mpi": {"ranks": n, "read_ms": read_ms, "render_ms_rank0": render_ms, "composite_ms": composite_ms,
                "ask_rounds": rounds, "bytes_received_per_rank": bytes,
                "bricks": tree.bricks.iter().map(|b| b.owned.clone()).collect::<Vec<_>>()},
        "covered_fraction": out.stats.covered_fraction(frame.pixel_count()),
        "heuristic": settings.heuristic.name(),
        "tf": tf.name,
        "dims": tree.dims,
        "machine": crate::machine::machine(),
        "version": crate::machine::VERSION,
    });
    if let Some(p) = &a.json {
        crate::output::write_json(p, &stats)?;
    }
    tracing::info!(
        "rendered over {n} ranks: render {render_ms:.1} ms (rank 0), composite {composite_ms:.1} ms, {rounds} ask rounds -> {}",
        a.out.display()
    );
    Ok(())
}
