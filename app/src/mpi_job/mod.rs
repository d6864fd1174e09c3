//! Sort-last over MPI (feature `mpi`, rsmpi over Open MPI): `render --mpi` renders one frame,
//! `serve --mpi` makes rank 0 a render server whose every frame all ranks render.
//!
//! Every rank builds the same k-d tree, reads only its brick (held box: owned box and ghost
//! layer) from the file, and renders its part of every pixel's ray with the reference caster.
//! The parts go to rank 0 by direct send; rank 0 asks the bricks what compositing still needs
//! (early termination, threshold crossings: at most two rounds) and composites in visibility
//! order. A generated builtin of up to 64 MiB is made whole on every rank and cropped, and its
//! bricks balance the transfer function's visible cells; a larger one is generated brick by
//! brick. Those, and a file's bricks, balance voxels (the tree would need the whole volume's
//! macro cells first).
//!
//! Rank 0 never blocks on another rank: it polls for each message up to a deadline, so a rank
//! that died or hangs becomes an error that names it ([`RankError::Silent`]) instead of a
//! frozen server. What MPI allows past that: with Open MPI's defaults, mpirun stops the whole
//! job when a rank dies (rank 0 gets SIGTERM, then SIGKILL); `mpirun --enable-recovery` keeps
//! the others running, and rank 0 then reports the silent rank. No rank can be replaced inside
//! a running job without ULFM, which Debian's Open MPI 4.1 lacks.

pub mod bench;
pub mod render;
pub mod serve;

use anyhow::{Context, Result};
use mpi::point_to_point::MatchedReceiveVec;
use mpi::request::StaticScope;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use render_backend::bricks::{Brick, KdTree, Region};
use render_backend::io::{self, LoadOptions};
use render_backend::raycast::{Reference, RenderOutput};
use render_backend::sortlast::{self, Answers, Ask, Partial, PARTIAL_FLOATS};
use render_backend::{builtin, grid::MacroGrid, RenderSettings, TransferFunction, Volume};
use reprojection::Camera;
use std::path::Path;
use std::time::{Duration, Instant};

pub const ROOT: i32 = 0;

/// Initializes MPI and runs `job` on this rank. A rank whose job fails says why and calls
/// MPI_Abort, which ends the whole job: the others may be waiting on it, and MPI_Finalize
/// would wait for them.
pub fn run_or_abort(job: impl FnOnce(&SimpleCommunicator) -> Result<()>) -> Result<()> {
    let universe = mpi::initialize().context("MPI is initialized already")?;
    let world = universe.world();
    match job(&world) {
        Ok(()) => Ok(()),
        Err(e) => {
            eprintln!("error: rank {}: {e:#}", world.rank());
            world.abort(2)
        }
    }
}
/// Parts, asks, answers and commands.
pub(crate) const TAG_DATA: mpi::Tag = 0;
/// A rank's reason for sending no parts (UTF-8).
const TAG_ERROR: mpi::Tag = 1;

#[derive(Debug, thiserror::Error)]
pub enum RankError {
    #[error("rank {rank}: {reason}")]
    Failed { rank: usize, reason: String },
    #[error(
        "rank {rank} took nothing and sent nothing for {:.1} s: it died or hangs, and this MPI job can render no more frames",
        .waited.as_secs_f64()
    )]
    Silent { rank: usize, waited: Duration },
    #[error("rank {rank} sent {got} floats, not parts of this {pixels}-pixel image")]
    Size { rank: usize, got: usize, pixels: usize },
}

impl RankError {
    /// A rank that sent nothing may be gone: the job cannot be trusted with another frame.
    pub fn is_fatal(&self) -> bool {
        !matches!(self, RankError::Failed { .. })
    }
}

/// This rank's brick of the volume, and the tree every rank builds alike.
pub struct Bricked {
    pub tree: KdTree,
    pub rank: usize,
    /// The brick's voxels (held box), with the whole volume's value range.
    pub data: Volume,
    /// The whole volume's geometry, without voxels: rays and depths are the single node's.
    pub geometry: Volume,
    pub read_ms: f64,
}

impl Bricked {
    /// Reads this rank's brick of `volume` (a file by strided reads; anything else loaded whole
    /// and cropped, its bricks balanced by `tf`'s visible cells). Collective: every rank calls it.
    pub fn open(
        world: &SimpleCommunicator,
        volume: &str,
        tf: &str,
        settings: &RenderSettings,
        opts: &LoadOptions,
    ) -> Result<Self> {
        let (rank, n) = (world.rank() as usize, world.size() as usize);
        let path = Path::new(volume);
        let t0 = Instant::now();
        let large = volume.strip_prefix("builtin:").map(large_builtin).transpose()?.flatten();
        let dims = large.or_else(|| io::volume_dims(path, opts).ok());
        let (tree, mut data, geometry) = match dims {
            Some(dims) => {
                let tree = KdTree::build(dims, n, &|r: &Region| r.iter().map(|x| x.len() as u64).product())?;
                let held = &tree.bricks[rank].held;
                let data = match large {
                    Some(_) => builtin::from_spec_region(&volume["builtin:".len()..], Some(held))?,
                    None => io::read_brick(path, held, opts)?,
                };
                let geometry = Volume::geometry_only(tree.dims, data.spacing)?;
                (tree, data, geometry)
            }
            None => {
                let v = io::load(volume, opts).with_context(|| format!("--volume {volume}"))?;
                let tf = TransferFunction::for_volume(tf, &v)?;
                let mut grid = MacroGrid::build(&v);
                grid.classify(&settings.lut(&tf));
                let tree = KdTree::for_grid(v.dims, &grid, n)?;
                let data = v.crop(&tree.bricks[rank].held)?;
                (tree, data, Volume::geometry_only(v.dims, v.spacing)?)
            }
        };
        // The whole volume's value range, as one node maps it (u8 keeps 0..255; other types
        // span their values): the held boxes cover the volume.
        let [lo, hi] = data.value_range;
        let (mut glo, mut ghi) = (0f32, 0f32);
        world.all_reduce_into(&lo, &mut glo, mpi::collective::SystemOperation::min());
        world.all_reduce_into(&hi, &mut ghi, mpi::collective::SystemOperation::max());
        data.set_value_range([glo, ghi]);
        Ok(Bricked { tree, rank, data, geometry, read_ms: t0.elapsed().as_secs_f64() * 1e3 })
    }

    /// [`Bricked::open`] with a command's scene flags (`--max-volume-mb`), and the transfer
    /// function `tf` names, mapped over the whole volume's value range.
    pub fn open_scene(
        world: &SimpleCommunicator,
        volume: &str,
        tf: &str,
        max_volume_mb: u64,
        settings: &RenderSettings,
    ) -> Result<(Self, TransferFunction)> {
        let opts = LoadOptions { max_bytes: max_volume_mb.saturating_mul(1 << 20), ..Default::default() };
        let b = Self::open(world, volume, tf, settings, &opts)?;
        let tf = TransferFunction::for_volume(tf, &b.data)?;
        Ok((b, tf))
    }

    pub fn brick(&self) -> &Brick {
        &self.tree.bricks[self.rank]
    }

    pub fn caster<'a>(&'a self, lut: &'a render_backend::tf::Lut, s: &'a RenderSettings) -> Reference<'a> {
        let b = self.brick();
        Reference::brick(&self.geometry, &self.data, &b.owned, &b.held, lut, s)
    }
}

/// A generated builtin up to this size is made whole on every rank, so that its bricks can
/// balance the transfer function's visible cells; a larger one is generated brick by brick
/// (its memory per rank falls as 1/N) and balanced by voxels, as a file is.
const WHOLE_BUILTIN_BYTES: usize = 64 << 20;

/// The dims of a builtin (`spec` after `builtin:`) too large to make whole on every rank.
fn large_builtin(spec: &str) -> Result<Option<[usize; 3]>> {
    let (name, n) = builtin::parse_spec(spec)?;
    let voxel_bytes = if name == "ct" { 2 } else { 1 };
    Ok((n * n * n * voxel_bytes > WHOLE_BUILTIN_BYTES).then_some([n; 3]))
}

/// What rank 0 measured compositing one frame.
pub struct Composited {
    pub out: RenderOutput,
    pub render_ms: f64,
    pub composite_ms: f64,
    pub rounds: u32,
    pub bytes_received: Vec<u64>,
}

/// Rank 0's side of one frame: its own parts, every other rank's, then the asks, then the
/// composite. Waits at most `wait` for any one message.
pub fn root_frame(
    world: &SimpleCommunicator,
    b: &Bricked,
    caster: &Reference<'_>,
    camera: &Camera,
    settings: &RenderSettings,
    wait: Duration,
) -> Result<Composited, RankError> {
    let n = world.size() as usize;
    let t = Instant::now();
    let parts = sortlast::partials(caster, camera);
    let render_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let pixels = parts.len();
    let mut all = vec![parts];
    let mut bytes = vec![0u64; n];
    // Every rank is heard, even after one failed, so none is left mid-protocol.
    let mut first_error = None;
    for (r, sent) in bytes.iter_mut().enumerate().skip(1) {
        match receive(world, r, wait) {
            Ok(wire) if wire.len() == pixels * PARTIAL_FLOATS => {
                *sent += wire.len() as u64 * 4;
                all.push(wire.chunks_exact(PARTIAL_FLOATS).map(Partial::decode).collect());
            }
            Ok(wire) => return Err(RankError::Size { rank: r, got: wire.len(), pixels }),
            Err(e @ RankError::Failed { .. }) => {
                first_error.get_or_insert(e);
            }
            Err(e) => return Err(e),
        }
    }
    if let Some(e) = first_error {
        return Err(e);
    }
    let order = b.tree.front_to_back(sortlast::eye_voxel(&b.geometry, camera));
    let mut answers = Answers::default();
    let mut rounds = 0;
    loop {
        let asked = sortlast::missing(&order, &all, settings, &answers);
        let done = asked.iter().all(|q| q.is_empty()) || rounds >= 4;
        for r in 1..n {
            send(world, r, vec![done as u8 as f32], wait)?;
        }
        if done {
            break;
        }
        rounds += 1;
        for (r, q) in asked.iter().enumerate().skip(1) {
            let flat: Vec<f32> = q.iter().flat_map(|&(i, a, t)| [f32::from_bits(i), a, t]).collect();
            send(world, r, flat, wait)?;
        }
        answers.insert(0, &asked[0], &sortlast::answer(caster, camera, &asked[0]));
        for (r, q) in asked.iter().enumerate().skip(1) {
            let wire = receive(world, r, wait)?;
            if wire.len() != q.len() * PARTIAL_FLOATS {
                return Err(RankError::Size { rank: r, got: wire.len(), pixels: q.len() });
            }
            bytes[r] += wire.len() as u64 * 4;
            let got: Vec<Partial> = wire.chunks_exact(PARTIAL_FLOATS).map(Partial::decode).collect();
            answers.insert(r, q, &got);
        }
    }
    let out = sortlast::composite_frame(&b.geometry, camera, settings, &order, &all, &answers);
    Ok(Composited { out, render_ms, composite_ms: t.elapsed().as_secs_f64() * 1e3, rounds, bytes_received: bytes })
}

/// Another rank's side of one frame: its parts, then answers until rank 0 says done. Returns
/// how long its parts took, in ms.
pub fn worker_frame(world: &SimpleCommunicator, caster: &Reference<'_>, camera: &Camera) -> f64 {
    let root = world.process_at_rank(ROOT);
    let t = Instant::now();
    let parts = sortlast::partials(caster, camera);
    let render_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut wire = Vec::with_capacity(parts.len() * PARTIAL_FLOATS);
    parts.iter().for_each(|p| p.encode(&mut wire));
    root.send_with_tag(&wire[..], TAG_DATA);
    loop {
        let (flag, _) = root.receive_vec_with_tag::<f32>(TAG_DATA);
        if flag.first().is_none_or(|f| *f > 0.5) {
            return render_ms;
        }
        let (q, _) = root.receive_vec_with_tag::<f32>(TAG_DATA);
        let asked: Vec<Ask> = q.chunks_exact(3).map(|c| (c[0].to_bits(), c[1], c[2])).collect();
        let mut wire = vec![];
        sortlast::answer(caster, camera, &asked).iter().for_each(|p| p.encode(&mut wire));
        root.send_with_tag(&wire[..], TAG_DATA);
    }
}

/// Instead of its parts: why this rank has none (rank 0 reports it, and the job goes on).
pub fn worker_refuse(world: &SimpleCommunicator, reason: &str) {
    world.process_at_rank(ROOT).send_with_tag(reason.as_bytes(), TAG_ERROR);
}

/// Sends `data` to rank `r`, waiting at most `wait` for the send to complete. A blocking send
/// to a rank that died never returns (Open MPI's shared-memory transport waits for it), so
/// sends from rank 0 are immediate and polled, like its receives.
pub fn send<T: mpi::datatype::Equivalence + 'static>(
    world: &SimpleCommunicator,
    r: usize,
    data: Vec<T>,
    wait: Duration,
) -> Result<(), RankError> {
    // MPI reads the buffer until the send completes, which for a dead rank is never, so it is
    // handed over as 'static and taken back only once MPI is done with it.
    let ptr: *mut [T] = Box::into_raw(data.into_boxed_slice());
    // SAFETY: `ptr` comes from `Box::into_raw` just above and is freed only below, after the
    // send completed; until then nothing else reads or writes it.
    let buf: &'static [T] = unsafe { &*ptr };
    let mut req = world.process_at_rank(r as i32).immediate_send_with_tag(StaticScope, buf, TAG_DATA);
    let start = Instant::now();
    loop {
        match req.test() {
            Ok(_) => {
                // SAFETY: the send completed, so MPI holds no reference to the buffer; `buf`
                // is not used again, and `ptr` is freed once.
                drop(unsafe { Box::from_raw(ptr) });
                return Ok(());
            }
            Err(pending) => req = pending,
        }
        let waited = start.elapsed();
        if waited > wait {
            // Never completed: MPI may still read the buffer, so it stays allocated.
            std::mem::forget(req);
            return Err(RankError::Silent { rank: r, waited });
        }
        std::thread::sleep(poll_pause(waited));
    }
}

/// Frames take milliseconds: a short sleep costs little latency and frees the core.
fn poll_pause(waited: Duration) -> Duration {
    Duration::from_micros(if waited < Duration::from_millis(2) { 20 } else { 200 })
}

/// The next message from rank `r`: its floats, or its refusal. Polls, so a rank that sent
/// nothing within `wait` is an error rather than a hang.
fn receive(world: &SimpleCommunicator, r: usize, wait: Duration) -> Result<Vec<f32>, RankError> {
    let p = world.process_at_rank(r as i32);
    let start = Instant::now();
    loop {
        if let Some((msg, status)) = p.immediate_matched_probe() {
            if status.tag() == TAG_ERROR {
                let (text, _) = (msg, status).matched_receive_vec::<u8>();
                return Err(RankError::Failed { rank: r, reason: String::from_utf8_lossy(&text).into_owned() });
            }
            return Ok((msg, status).matched_receive_vec::<f32>().0);
        }
        let waited = start.elapsed();
        if waited > wait {
            return Err(RankError::Silent { rank: r, waited });
        }
        std::thread::sleep(poll_pause(waited));
    }
}
