//! Sort-last over MPI (feature `mpi`, rsmpi over Open MPI): `render --mpi` renders one frame,
//! `serve --mpi` makes rank 0 a render server whose every frame all ranks render.
//!
//! Every rank builds the same k-d tree, reads only its brick (held box: owned box and ghost
//! layer) from the file, and renders its part of every pixel's ray ([`BrickBackend`]: SIMD
//! packets by default, or the reference caster).
//! By direct send the parts go to rank 0, which asks the bricks what compositing still needs
//! (early termination, threshold crossings: at most two rounds) and composites in visibility
//! order; by binary swap ([`swap`]) the ranks composite a share of the image each. A builtin is generated brick alone. The bricks balance the transfer function's
//! visible macro cells; the ranks build the whole volume's grid from one slab each first.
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
pub mod swap;

use anyhow::{Context, Result};
use mpi::datatype::PartitionMut;
use mpi::request::StaticScope;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use render_backend::bricks::{Brick, KdTree, Region};
use render_backend::cpu::brick::CpuBrick;
use render_backend::cpu::SimdPath;
use render_backend::grid::{self, MacroGrid};
use render_backend::io::{self, LoadOptions};
use render_backend::raycast::{Reference, RenderOutput};
use render_backend::sortlast::{self, Ask, BrickCaster, Compositor, Partial, Parts, PARTIAL_FLOATS};
use render_backend::{builtin, RenderSettings, TransferFunction, Volume};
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
    #[error(
        "a rank took no part in a collective for {:.1} s: one died or hangs, and this MPI job can render no more frames",
        .waited.as_secs_f64()
    )]
    SilentCollective { waited: Duration },
    #[error("rank {rank} sent {got} floats, not records of this {pixels}-pixel image")]
    Size { rank: usize, got: usize, pixels: usize },
}

impl RankError {
    /// A rank that sent nothing may be gone: the job cannot be trusted with another frame.
    pub fn is_fatal(&self) -> bool {
        !matches!(self, RankError::Failed { .. })
    }
}

/// What renders each rank's brick (`--backend` with `--mpi`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BrickBackend {
    /// SIMD packets on a path, skipping empty cells of the brick's own grid unless `skip` is
    /// off: the single-node cpu frame, bit for bit (tests/tests/sortlast.rs).
    Cpu { simd: SimdPath, skip: bool },
    /// One ray at a time: the single-node reference frame, bit for bit.
    Reference,
}

impl BrickBackend {
    pub fn from_args(a: &crate::cmd::common::BackendArgs) -> Result<Self> {
        use crate::cmd::common::BackendArg;
        // Each rank's caster spreads over every core it has; mpirun places the ranks.
        anyhow::ensure!(
            a.threads == 0
                && a.tile == "16x16"
                && a.scheduler == "rayon"
                && !a.lane_refill
                && !a.no_skip_tree
                && !a.no_cubes,
            "--threads, --tile, --scheduler, --lane-refill, --no-skip-tree and --no-cubes apply to one node's cpu \
             backend, not to --mpi"
        );
        match a.backend {
            BackendArg::Reference => Ok(Self::Reference),
            BackendArg::Cpu => {
                let simd: SimdPath = a.simd.parse().map_err(|e: String| anyhow::anyhow!("--simd: {e}"))?;
                anyhow::ensure!(simd.supported(), "--simd {}: this CPU does not support it", simd.name());
                Ok(Self::Cpu { simd, skip: !a.no_skip })
            }
            BackendArg::Gpu => anyhow::bail!("--mpi renders bricks with --backend cpu or reference, not gpu"),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Cpu { .. } => "cpu",
            Self::Reference => "reference",
        }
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
    pub backend: BrickBackend,
    /// The min/max grid of `data`, for the cpu caster's empty-space skipping (built once).
    grid: Option<MacroGrid>,
}

impl Bricked {
    /// Reads this rank's brick of `volume`: a file by strided reads, a builtin generated brick
    /// alone, anything else loaded whole and cropped. The bricks balance `tf`'s visible cells,
    /// from the whole volume's grid ([`slab_tree`] where no rank holds the whole). Collective:
    /// every rank calls it.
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
        let builtin = volume.strip_prefix("builtin:");
        let dims = match builtin {
            Some(spec) => {
                let (_, edge) = builtin::parse_spec(spec)?;
                Some([edge; 3])
            }
            None => io::volume_dims(path, opts).ok(),
        };
        let read = |r: &Region| -> Result<Volume> {
            Ok(match builtin {
                Some(spec) => builtin::from_spec_region(spec, Some(r))?,
                None => io::read_brick(path, r, opts)?,
            })
        };
        let (tree, mut data, geometry) = match dims {
            Some(dims) => {
                let tree = slab_tree(world, dims, &read, tf, settings)?;
                let data = read(&tree.bricks[rank].held)?;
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
        data.set_value_range(all_range(world, data.value_range));
        let read_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(Bricked { tree, rank, data, geometry, read_ms, backend: BrickBackend::Reference, grid: None })
    }

    /// Renders with `backend` (the reference caster unless this is called).
    pub fn with_backend(self, backend: BrickBackend) -> Self {
        let grid = matches!(backend, BrickBackend::Cpu { skip: true, .. }).then(|| MacroGrid::build(&self.data));
        Self { backend, grid, ..self }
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

    /// This rank's caster for one transfer function's `lut` (the cpu caster makes its own
    /// empty flags from the grid).
    pub fn caster<'a>(&'a self, lut: &'a render_backend::tf::Lut, s: &'a RenderSettings) -> Box<dyn BrickCaster + 'a> {
        let b = self.brick();
        match self.backend {
            BrickBackend::Reference => {
                Box::new(Reference::brick(&self.geometry, &self.data, &b.owned, &b.held, lut, s))
            }
            BrickBackend::Cpu { simd, .. } => {
                Box::new(CpuBrick::new(&self.geometry, &self.data, b, lut, s, self.grid.as_ref(), simd))
            }
        }
    }
}

/// The union of every rank's value range. Collective.
fn all_range(world: &SimpleCommunicator, [lo, hi]: [f32; 2]) -> [f32; 2] {
    let (mut glo, mut ghi) = (0f32, 0f32);
    world.all_reduce_into(&lo, &mut glo, mpi::collective::SystemOperation::min());
    world.all_reduce_into(&hi, &mut ghi, mpi::collective::SystemOperation::max());
    [glo, ghi]
}

/// The k-d tree of a volume of `dims`, balanced by `tf`'s visible macro cells, without any
/// rank holding the whole volume or its grid: each classifies one slab of cell layers, a layer
/// (one cell's slices and their margins) at a time, and the ranks gather one flag per cell.
/// The flags are the ones a single node's grid has, so the tree is its tree. Costs each rank
/// a second read of about 1/N of the voxels (10 slices per 8), one layer's slices at a time,
/// and a byte per cell (2 MiB at 1024³). Collective.
fn slab_tree(
    world: &SimpleCommunicator,
    dims: [usize; 3],
    read: &dyn Fn(&Region) -> Result<Volume>,
    tf: &str,
    settings: &RenderSettings,
) -> Result<KdTree> {
    let (rank, n) = (world.rank() as usize, world.size() as usize);
    let cells = grid::cells_for(dims);
    let per_layer = cells[0] * cells[1];
    let layers = |r: usize| r * cells[2] / n..(r + 1) * cells[2] / n;
    let mut raw = Vec::with_capacity(layers(rank).len() * per_layer);
    let mut range = [f32::INFINITY, f32::NEG_INFINITY];
    for k in layers(rank) {
        let zs = grid::layer_slices(dims, k);
        let z0 = zs.start;
        let slab = read(&[0..dims[0], 0..dims[1], zs])?;
        range = [range[0].min(slab.value_range[0]), range[1].max(slab.value_range[1])];
        raw.extend(grid::layer_minmax_raw(&slab, dims, z0, k));
    }
    // What the transfer function is made for: one voxel's metadata (a window the header
    // names), mapped over the whole range, as the single node's volume is.
    let mut meta = read(&[0..1, 0..1, 0..1])?;
    meta.set_value_range(all_range(world, range));
    let lut = settings.lut(&TransferFunction::for_volume(tf, &meta)?);
    let mine: Vec<u8> = grid::empty_cells(&raw, meta.normalization(), &lut).into_iter().map(u8::from).collect();
    let counts: Vec<mpi::Count> = (0..n).map(|r| (layers(r).len() * per_layer) as mpi::Count).collect();
    let displs: Vec<mpi::Count> = counts.iter().scan(0, |at, &c| Some(std::mem::replace(at, *at + c))).collect();
    let mut empty = vec![0u8; cells.iter().product()];
    world.all_gather_varcount_into(&mine[..], &mut PartitionMut::new(&mut empty[..], &counts[..], &displs[..]));
    Ok(KdTree::for_cells(dims, grid::CELL, cells, &|ci| empty[ci] != 0, n)?)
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
    caster: &dyn BrickCaster,
    camera: &Camera,
    settings: &RenderSettings,
    wait: Duration,
    phases: Phases,
) -> Result<Composited, RankError> {
    let n = world.size() as usize;
    let t = Instant::now();
    let parts = caster.partials(camera);
    let render_ms = t.elapsed().as_secs_f64() * 1e3;
    let pixels = parts.len();
    // Sparse, as the other ranks send theirs: the walks then read a few MB, not 180 MB of
    // dense parts at 1080p.
    let wire = sortlast::encode_sparse(&parts);
    let got = wire.len();
    let own = Parts::from_wire(wire, pixels).ok_or(RankError::Size { rank: 0, got, pixels })?;
    drop(parts);
    phases.parts_done(world);
    let t = Instant::now();
    let mut all = vec![own];
    let mut bytes = vec![0u64; n];
    // Every rank is heard, even after one failed, so none is left mid-protocol.
    let mut first_error = None;
    for (r, sent) in bytes.iter_mut().enumerate().skip(1) {
        match receive(world, r, wait) {
            Ok(wire) => {
                *sent += wire.len() as u64 * 4;
                let got = wire.len();
                all.push(Parts::from_wire(wire, pixels).ok_or(RankError::Size { rank: r, got, pixels })?);
            }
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
    let mut c = Compositor::new(&b.geometry, camera, settings, order, all);
    let mut rounds = 0;
    loop {
        let asked = c.next();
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
        c.insert(0, &asked[0], &caster.answer(camera, &asked[0]));
        for (r, q) in asked.iter().enumerate().skip(1) {
            let wire = receive(world, r, wait)?;
            if wire.len() != q.len() * PARTIAL_FLOATS {
                return Err(RankError::Size { rank: r, got: wire.len(), pixels: q.len() });
            }
            bytes[r] += wire.len() as u64 * 4;
            let got: Vec<Partial> = wire.chunks_exact(PARTIAL_FLOATS).map(Partial::decode).collect();
            c.insert(r, q, &got);
        }
    }
    let out = c.finish();
    Ok(Composited { out, render_ms, composite_ms: t.elapsed().as_secs_f64() * 1e3, rounds, bytes_received: bytes })
}

/// Another rank's side of one frame: its parts, then answers until rank 0 says done. Returns
/// how long its parts took, in ms. Its sends and receives are polled ([`from_root`]).
pub fn worker_frame(
    world: &SimpleCommunicator,
    caster: &dyn BrickCaster,
    camera: &Camera,
    phases: Phases,
) -> Result<f64, RankError> {
    let t = Instant::now();
    let parts = caster.partials(camera);
    let render_ms = t.elapsed().as_secs_f64() * 1e3;
    let wire = sortlast::encode_sparse(&parts);
    drop(parts);
    phases.parts_done(world);
    send(world, ROOT as usize, wire, Duration::MAX)?;
    loop {
        let flag = from_root::<f32>(world);
        if flag.first().is_none_or(|f| *f > 0.5) {
            return Ok(render_ms);
        }
        let q = from_root::<f32>(world);
        let asked: Vec<Ask> = q.chunks_exact(3).map(|c| (c[0].to_bits(), c[1], c[2])).collect();
        let mut wire = vec![];
        caster.answer(camera, &asked).iter().for_each(|p| p.encode(&mut wire));
        send(world, ROOT as usize, wire, Duration::MAX)?;
    }
}

/// Whether the ranks meet between their parts and the compositing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phases {
    /// Each rank sends as soon as its parts are done (serving, rendering): the frame is ready
    /// soonest.
    Overlapped,
    /// A barrier after the parts (`bench composite`), so rank 0's composite ms is the cost of
    /// compositing alone, not also its wait for the slowest rank's parts (which render ms has).
    Separate,
}

impl Phases {
    /// The barrier, when separate ([`polled_barrier`]).
    pub(crate) fn parts_done(self, world: &SimpleCommunicator) {
        if self == Phases::Separate {
            polled_barrier(world);
        }
    }
}

/// A barrier that waits without spinning (as [`from_root`]), without a deadline: only the
/// bench meets at one, and a rank that fails aborts its job. Open MPI's blocking barrier spins,
/// so ranks that finished first would take the cores rank 0 still composites on.
pub(crate) fn polled_barrier(world: &SimpleCommunicator) {
    let mut req = world.immediate_barrier();
    let start = Instant::now();
    loop {
        match req.test() {
            Ok(_) => return,
            Err(pending) => req = pending,
        }
        std::thread::sleep(poll_pause(start.elapsed()));
    }
}

/// The next message from rank 0, for a rank that waits on it (between frames, and for asks
/// while rank 0 composites). Open MPI's blocking receive spins on its core (it only yields
/// when oversubscribed, and a yield is no sleep), so three waiting ranks on a two-core machine
/// took the cores rank 0 composites on, and an idle `serve --mpi` took them from the display.
/// Rank 0 does not die silently here: mpirun ends the job when it does.
pub(crate) fn from_root<T: mpi::datatype::Equivalence + Default + Clone + 'static>(
    world: &SimpleCommunicator,
) -> Vec<T> {
    receive_typed::<T>(world, ROOT as usize, Duration::MAX).unwrap_or_default()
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
    Sending::start(world, r, data).finish(wait)
}

/// An immediate send under way: its buffer stays allocated until MPI is done with it. One
/// dropped unfinished (a frame that failed on another rank's account) is abandoned: its
/// request and buffer are leaked, since MPI may still read the buffer.
pub(crate) struct Sending<T: 'static> {
    /// `None` once finished.
    req: Option<mpi::request::Request<'static, [T], StaticScope>>,
    ptr: *mut [T],
    rank: usize,
}

impl<T: mpi::datatype::Equivalence + 'static> Sending<T> {
    pub(crate) fn start(world: &SimpleCommunicator, r: usize, data: Vec<T>) -> Self {
        // MPI reads the buffer until the send completes, which for a dead rank is never, so it
        // is handed over as 'static and taken back only once MPI is done with it.
        let ptr: *mut [T] = Box::into_raw(data.into_boxed_slice());
        // SAFETY: `ptr` comes from `Box::into_raw` just above and is freed only in `finish`,
        // after the send completed; until then nothing else reads or writes it.
        let buf: &'static [T] = unsafe { &*ptr };
        let req = world.process_at_rank(r as i32).immediate_send_with_tag(StaticScope, buf, TAG_DATA);
        Self { req: Some(req), ptr, rank: r }
    }

    /// Waits at most `wait` for the send to complete.
    pub(crate) fn finish(mut self, wait: Duration) -> Result<(), RankError> {
        let Some(mut req) = self.req.take() else { return Ok(()) };
        let start = Instant::now();
        loop {
            match req.test() {
                Ok(_) => {
                    // SAFETY: the send completed, so MPI holds no reference to the buffer; it
                    // is not used again (`req` is gone, so drop leaves it), and is freed once.
                    drop(unsafe { Box::from_raw(self.ptr) });
                    return Ok(());
                }
                Err(pending) => req = pending,
            }
            let waited = start.elapsed();
            if waited > wait {
                // Never completed: MPI may still read the buffer, so it stays allocated.
                std::mem::forget(req);
                return Err(RankError::Silent { rank: self.rank, waited });
            }
            std::thread::sleep(poll_pause(waited));
        }
    }
}

impl<T: 'static> Drop for Sending<T> {
    fn drop(&mut self) {
        // rsmpi panics on a request dropped incomplete; MPI may still read the buffer.
        if let Some(req) = self.req.take() {
            std::mem::forget(req);
        }
    }
}

/// `MPI_Allreduce` of `mine` by `op`, immediate and polled up to `wait`: a collective with a
/// dead rank never completes, and rank 0 must not block on one. With two ranks the other is
/// the one named.
pub(crate) fn all_reduce<T: mpi::datatype::Equivalence + Clone + 'static>(
    world: &SimpleCommunicator,
    mine: Vec<T>,
    op: mpi::collective::SystemOperation,
    wait: Duration,
) -> Result<Vec<T>, RankError> {
    // As in `Sending`: MPI holds both buffers until the reduction completes, which with a
    // dead rank is never, so they are 'static and freed only after completion.
    let out: *mut [T] = Box::into_raw(mine.clone().into_boxed_slice());
    let send: *mut [T] = Box::into_raw(mine.into_boxed_slice());
    // SAFETY: both pointers come from `Box::into_raw` just above, are distinct allocations,
    // and are freed only below, after MPI completed the reduction; until then only MPI touches
    // them.
    let (sendbuf, recvbuf): (&'static [T], &'static mut [T]) = unsafe { (&*send, &mut *out) };
    let mut req = world.immediate_all_reduce_into(StaticScope, sendbuf, recvbuf, op);
    let start = Instant::now();
    loop {
        match req.test() {
            Ok(_) => {
                // SAFETY: the reduction completed, so MPI holds no reference to either buffer;
                // each is reclaimed once.
                drop(unsafe { Box::from_raw(send) });
                return Ok(unsafe { Box::from_raw(out) }.into_vec());
            }
            Err(pending) => req = pending,
        }
        let waited = start.elapsed();
        if waited > wait {
            // Never completed: MPI may still use the buffers, so they stay allocated.
            std::mem::forget(req);
            return Err(match world.size() {
                2 => RankError::Silent { rank: 1 - world.rank() as usize, waited },
                _ => RankError::SilentCollective { waited },
            });
        }
        std::thread::sleep(poll_pause(waited));
    }
}

/// A probed message's data, received immediately and polled until `wait` has passed since
/// `start`. A blocking receive never returns when the sender dies mid-transfer: Open MPI's
/// shared-memory single copy reads the sender's memory ("Read -1, expected 12288, errno = 3"
/// in the lost-rank test), and the receive waits on.
fn receive_matched<T: mpi::datatype::Equivalence + Default + Clone + 'static>(
    msg: mpi::point_to_point::Message,
    status: &mpi::point_to_point::Status,
    r: usize,
    start: Instant,
    wait: Duration,
) -> Result<Vec<T>, RankError> {
    let count = status.count(T::equivalent_datatype()).max(0) as usize;
    // As in `Sending`: MPI writes the buffer until the receive completes, so it is 'static and
    // taken back only then.
    let ptr: *mut [T] = Box::into_raw(vec![T::default(); count].into_boxed_slice());
    // SAFETY: `ptr` comes from `Box::into_raw` just above and is reclaimed only below, after
    // the receive completed; until then only MPI touches it.
    let buf: &'static mut [T] = unsafe { &mut *ptr };
    let mut req = msg.immediate_matched_receive_into(StaticScope, buf);
    loop {
        match req.test() {
            // SAFETY: the receive completed, so MPI holds no reference to the buffer.
            Ok(_) => return Ok(unsafe { Box::from_raw(ptr) }.into_vec()),
            Err(pending) => req = pending,
        }
        let waited = start.elapsed();
        if waited > wait {
            // Never completed: MPI may still write the buffer, so it stays allocated.
            std::mem::forget(req);
            return Err(RankError::Silent { rank: r, waited });
        }
        std::thread::sleep(poll_pause(waited));
    }
}

/// Frames take milliseconds: a short sleep costs little latency and frees the core. A rank
/// idle for longer (a server between frames) wakes a thousand times a second.
fn poll_pause(waited: Duration) -> Duration {
    Duration::from_micros(match waited.as_millis() {
        0..2 => 20,
        2..100 => 200,
        _ => 1000,
    })
}

/// The next message from rank `r`: its floats, or its refusal. Polls, so a rank that sent
/// nothing within `wait` is an error rather than a hang.
pub(crate) fn receive(world: &SimpleCommunicator, r: usize, wait: Duration) -> Result<Vec<f32>, RankError> {
    receive_typed::<f32>(world, r, wait)
}

/// [`receive`], of any element type.
fn receive_typed<T: mpi::datatype::Equivalence + Default + Clone + 'static>(
    world: &SimpleCommunicator,
    r: usize,
    wait: Duration,
) -> Result<Vec<T>, RankError> {
    let p = world.process_at_rank(r as i32);
    let start = Instant::now();
    loop {
        if let Some((msg, status)) = p.immediate_matched_probe() {
            if status.tag() == TAG_ERROR {
                let text = receive_matched::<u8>(msg, &status, r, start, wait)?;
                return Err(RankError::Failed { rank: r, reason: String::from_utf8_lossy(&text).into_owned() });
            }
            return receive_matched::<T>(msg, &status, r, start, wait);
        }
        let waited = start.elapsed();
        if waited > wait {
            return Err(RankError::Silent { rank: r, waited });
        }
        std::thread::sleep(poll_pause(waited));
    }
}
