//! Binary swap over MPI (`--compositing binary-swap`): every rank composites a share of the
//! image, where direct send has rank 0 composite all of it. The rules are
//! `render_backend::sortlast`'s (chain, totals, crossings, fold); this file moves their
//! buffers. Every message is immediate and polled up to `wait`: point to point, and for the
//! totals of the relative-threshold and entry/exit-mean heuristics one `MPI_Iallreduce` each
//! (max of the opacity, min of the first entry's key).

use super::{all_reduce, receive, Bricked, RankError, Sending, ROOT};
use mpi::collective::SystemOperation;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use render_backend::raycast::{render_pixels, RayResult, RenderOutput};
use render_backend::sortlast::{self, BrickCaster, Piece, Totals};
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
) -> Result<Swapped, RankError> {
    let (rank, n) = (b.rank, world.size() as usize);
    let t = Instant::now();
    let parts = caster.partials(camera, b.is_front(camera));
    let render_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let px = parts.len();
    let mut bytes_sent = 0u64;
    let floats = |v: &[f32]| v.len() as u64 * 4;

    // 1. The chain: the opacity in front of each brick.
    let order = b.tree.front_to_back(sortlast::eye_voxel(&b.geometry, camera));
    let place = order.iter().position(|&o| o == rank).expect("every rank's brick is in the order");
    let front = match place {
        0 => vec![0f32; px],
        _ => expect_len(receive(world, order[place - 1], wait)?, px, order[place - 1])?,
    };
    if let Some(&next) = order.get(place + 1) {
        let v = sortlast::next_front(&parts, &front, s);
        bytes_sent += floats(&v);
        Sending::start(world, next, v).finish(wait)?;
    }
    let mut pieces = sortlast::pieces(caster, camera, place as u32, &parts, &front, s);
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
    sortlast::cross(caster, camera, &mut pieces, &front, s, totals.as_ref());
    drop(front);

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
            let theirs = sortlast::decode_sparse::<Piece>(&wire, st.keep.len()).ok_or(RankError::Size {
                rank: st.partner,
                got: wire.len(),
                pixels: st.keep.len(),
            })?;
            for (p, q) in pieces[st.keep.clone()].iter_mut().zip(&theirs) {
                *p = sortlast::fold(p, q);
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
            let mut wire = Vec::with_capacity(held.len() * RESULT_FLOATS);
            held.clone().for_each(|i| encode_result(&finished(i), &mut wire));
            bytes_sent += floats(&wire);
            Sending::start(world, ROOT as usize, wire).finish(wait)?;
        }
        return Ok(Swapped { out: None, render_ms, composite_ms: t.elapsed().as_secs_f64() * 1e3, bytes_sent });
    }
    // Results as their floats: a `RayResult` carries room for layers, several times the size.
    let mut results = vec![0f32; px * RESULT_FLOATS];
    let mut mine = Vec::with_capacity(held.len() * RESULT_FLOATS);
    held.clone().for_each(|i| encode_result(&finished(i), &mut mine));
    results[held.start * RESULT_FLOATS..held.end * RESULT_FLOATS].copy_from_slice(&mine);
    drop((pieces, mine));
    for r in 1..n {
        let theirs = sortlast::swap_plan(r, n, px).1;
        if theirs.is_empty() {
            continue;
        }
        let wire = expect_len(receive(world, r, wait)?, theirs.len() * RESULT_FLOATS, r)?;
        results[theirs.start * RESULT_FLOATS..theirs.end * RESULT_FLOATS].copy_from_slice(&wire);
    }
    let deferred = s.shading.filter(|_| s.deferred());
    let out = render_pixels(&b.geometry, camera, s.depth_precision, deferred, 1, |i, _, _| {
        decode_result(&results[i * RESULT_FLOATS..(i + 1) * RESULT_FLOATS])
    });
    Ok(Swapped { out: Some(out), render_ms, composite_ms: t.elapsed().as_secs_f64() * 1e3, bytes_sent })
}

fn expect_len(v: Vec<f32>, want: usize, rank: usize) -> Result<Vec<f32>, RankError> {
    if v.len() == want {
        Ok(v)
    } else {
        Err(RankError::Size { rank, got: v.len(), pixels: want })
    }
}

fn encode_result(r: &RayResult, out: &mut Vec<f32>) {
    let [c0, c1, c2, a] = r.rgba;
    let [n0, n1, n2] = r.normal;
    let d = r.depth_t.unwrap_or(f32::NAN);
    out.extend_from_slice(&[c0, c1, c2, a, d, n0, n1, n2, r.samples as f32, r.hit as u8 as f32]);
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
