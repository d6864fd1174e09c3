//! Binary swap over MPI (`--compositing binary-swap`): every rank composites a share of the
//! image, where direct send has rank 0 composite all of it. The rules are
//! `render_backend::sortlast`'s (chain, totals, crossings, fold); this file moves their
//! buffers, sparse ([`sortlast::encode_sparse`]: chain opacities, pieces and finished rays).
//! Every message is immediate and polled up to `wait`: point to point, and for the
//! totals of the relative-threshold and entry/exit-mean heuristics one `MPI_Iallreduce` each
//! (max of the opacity, min of the first entry's key).

use super::{all_reduce, receive, Bricked, Phases, RankError, Sending, ROOT};
use mpi::collective::SystemOperation;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use render_backend::raycast::{render_results, RayResult, RenderOutput};
use render_backend::sortlast::{self, BrickCaster, Piece, Sparse, Totals, WireRecord};
use render_backend::RenderSettings;
use reprojection::Camera;
use std::time::{Duration, Instant};

/// Floats per finished ray on the way to rank 0.
const RESULT_FLOATS: usize = 10;

/// One rank's side of a binary-swap frame.
pub struct Swapped {
    /// Rank 0's frame (`None` on the others).
    pub out: Option<RenderOutput>,
    /// This rank's parts.
    pub render_ms: f64,
    /// From this rank's parts done to its share sent (rank 0: to the frame assembled).
    pub composite_ms: f64,
    pub bytes_sent: u64,
}

/// Every rank's side of one frame (collective): parts, the chain in visibility order, the
/// totals where the heuristic needs them, the crossings, the swap rounds, and each share to
/// rank 0, which assembles the frame.
pub fn swap_frame(
    world: &SimpleCommunicator,
    b: &Bricked,
    caster: &dyn BrickCaster,
    camera: &Camera,
    s: &RenderSettings,
    wait: Duration,
    phases: Phases,
) -> Result<Swapped, RankError> {
    let (rank, n) = (b.rank, world.size() as usize);
    let t = Instant::now();
    let parts = caster.partials(camera);
    let render_ms = t.elapsed().as_secs_f64() * 1e3;
    phases.parts_done(world);
    let t = Instant::now();
    let px = parts.len();
    let mut bytes_sent = 0u64;
    let floats = |v: &[f32]| v.len() as u64 * 4;

    // 1. The chain: the opacity in front of each brick.
    let order = b.tree.front_to_back(sortlast::eye_voxel(&b.geometry, camera));
    let place = order.iter().position(|&o| o == rank).expect("every rank's brick is in the order");
    let front = match place {
        0 => vec![0f32; px],
        _ => {
            let from = order[place - 1];
            let wire = receive(world, from, wait)?;
            let got = wire.len();
            let front = Sparse::<Front>::from_wire(wire, px).ok_or(RankError::Size { rank: from, got, pixels: px })?;
            front.iter().map(|f| f.0).collect()
        }
    };
    if let Some(&next) = order.get(place + 1) {
        let v: Vec<Front> = sortlast::next_front(&parts, &front, s).into_iter().map(Front).collect();
        let wire = sortlast::encode_sparse(&v);
        bytes_sent += floats(&wire);
        Sending::start(world, next, wire).finish(wait)?;
    }
    let (mut pieces, own) = sortlast::pieces(caster, camera, place as u32, &parts, &front, s);
    drop(parts);

    // 2. The totals, then the crossings.
    let totals = match Totals::needed(s) {
        true => {
            let mine = Totals::of(&pieces);
            Some(Totals {
                alpha: all_reduce(world, mine.alpha, SystemOperation::max(), wait)?,
                entry_key: all_reduce(world, mine.entry_key, SystemOperation::min(), wait)?,
            })
        }
        false => None,
    };
    sortlast::cross(caster, camera, &mut pieces, &own, &front, s, totals.as_ref());
    drop((front, own));

    // 3. The swap rounds.
    let (steps, held) = sortlast::swap_plan(rank, n, px);
    for st in &steps {
        let sending = (!st.give.is_empty()).then(|| {
            let wire = sortlast::encode_sparse(&pieces[st.give.clone()]);
            bytes_sent += floats(&wire);
            Sending::start(world, st.partner, wire)
        });
        if !st.keep.is_empty() {
            let wire = receive(world, st.partner, wait)?;
            let got = wire.len();
            // Read where they lie, as direct send's parts are: no second copy of half the pieces.
            let theirs = Sparse::<Piece>::from_wire(wire, st.keep.len()).ok_or(RankError::Size {
                rank: st.partner,
                got,
                pixels: st.keep.len(),
            })?;
            for (k, p) in pieces[st.keep.clone()].iter_mut().enumerate() {
                *p = sortlast::fold(p, &theirs.get(k));
            }
        }
        if let Some(sending) = sending {
            sending.finish(wait)?;
        }
    }

    // 4. Each share, finished, to rank 0.
    let finished = |i: usize| sortlast::finish(&pieces[i], s);
    if rank != ROOT as usize {
        if !held.is_empty() {
            let share: Vec<Finished> = held.clone().map(|i| Finished::of(&finished(i))).collect();
            let wire = sortlast::encode_sparse(&share);
            bytes_sent += floats(&wire);
            Sending::start(world, ROOT as usize, wire).finish(wait)?;
        }
        return Ok(Swapped { out: None, render_ms, composite_ms: t.elapsed().as_secs_f64() * 1e3, bytes_sent });
    }
    // Results as their floats: a `RayResult` carries room for layers, several times the size.
    let mut results = vec![0f32; px * RESULT_FLOATS];
    let mut mine = Vec::with_capacity(held.len() * RESULT_FLOATS);
    held.clone().for_each(|i| mine.extend_from_slice(&encode_result(&finished(i))));
    results[held.start * RESULT_FLOATS..held.end * RESULT_FLOATS].copy_from_slice(&mine);
    drop((pieces, mine));
    for r in 1..n {
        let theirs = sortlast::swap_plan(r, n, px).1;
        if theirs.is_empty() {
            continue;
        }
        let wire = receive(world, r, wait)?;
        let got = wire.len();
        let share = Sparse::<Finished>::from_wire(wire, theirs.len()).ok_or(RankError::Size {
            rank: r,
            got,
            pixels: theirs.len(),
        })?;
        let at = &mut results[theirs.start * RESULT_FLOATS..theirs.end * RESULT_FLOATS];
        at.chunks_exact_mut(RESULT_FLOATS).enumerate().for_each(|(k, at)| at.copy_from_slice(&share.get(k).0));
    }
    let out =
        render_results(&b.geometry, camera, s, |i| decode_result(&results[i * RESULT_FLOATS..(i + 1) * RESULT_FLOATS]));
    Ok(Swapped { out: Some(out), render_ms, composite_ms: t.elapsed().as_secs_f64() * 1e3, bytes_sent })
}

/// A chain opacity on the wire: most are 0 (nothing in front) or [`sortlast::DONE`].
#[derive(Clone, Copy, Debug)]
struct Front(f32);

impl Default for Front {
    fn default() -> Self {
        Front(0.0)
    }
}

/// Bit for bit, so that a value travels exactly.
impl PartialEq for Front {
    fn eq(&self, o: &Self) -> bool {
        self.0.to_bits() == o.0.to_bits()
    }
}

impl WireRecord for Front {
    const FLOATS: usize = 1;
    fn encode(&self, out: &mut Vec<f32>) {
        out.push(self.0)
    }
    fn decode(f: &[f32]) -> Self {
        Front(f[0])
    }
    fn common() -> Self {
        Front(sortlast::DONE)
    }
}

/// A finished ray on its way to rank 0 (`encode_result`'s floats): most are misses, or hit
/// nothing.
#[derive(Clone, Copy, Debug)]
struct Finished([f32; RESULT_FLOATS]);

impl Finished {
    fn of(r: &RayResult) -> Self {
        Finished(encode_result(r))
    }
}

impl Default for Finished {
    fn default() -> Self {
        Finished::of(&RayResult::MISS)
    }
}

/// Bit for bit (an absent depth is NaN).
impl PartialEq for Finished {
    fn eq(&self, o: &Self) -> bool {
        self.0.iter().zip(&o.0).all(|(a, b)| a.to_bits() == b.to_bits())
    }
}

impl WireRecord for Finished {
    const FLOATS: usize = RESULT_FLOATS;
    fn encode(&self, out: &mut Vec<f32>) {
        out.extend_from_slice(&self.0)
    }
    fn decode(f: &[f32]) -> Self {
        Finished(f.try_into().expect("sparse records hand FLOATS floats"))
    }
    fn common() -> Self {
        Finished::of(&RayResult { hit: true, ..RayResult::MISS })
    }
}

fn encode_result(r: &RayResult) -> [f32; RESULT_FLOATS] {
    let [c0, c1, c2, a] = r.rgba;
    let [n0, n1, n2] = r.normal;
    let d = r.depth_t.unwrap_or(f32::NAN);
    [c0, c1, c2, a, d, n0, n1, n2, r.samples as f32, r.hit as u8 as f32]
}

fn decode_result(f: &[f32]) -> RayResult {
    RayResult {
        rgba: [f[0], f[1], f[2], f[3]],
        depth_t: (!f[4].is_nan()).then_some(f[4]),
        normal: [f[5], f[6], f[7]],
        samples: f[8] as u32,
        hit: f[9] > 0.5,
        segments: Default::default(),
    }
}
