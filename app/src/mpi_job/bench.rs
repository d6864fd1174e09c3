//! `voxwarp bench composite` under `mpirun -n N`: each size renders one untimed frame, then
//! `--frames` timed ones, by each `--compositing` method `render --mpi` and `serve --mpi` use.
//! The ranks meet at a barrier between their parts and the compositing ([`Phases::Separate`]),
//! so the two are timed apart: render time is the slowest rank's parts; composite time is
//! rank 0's from the barrier to the frame composited (direct send: receiving, asks,
//! compositing; binary swap: the chain, the rounds and gathering the shares); frame time is
//! rank 0's whole frame, both and the barrier.

use super::swap::swap_frame;
use super::{polled_barrier, root_frame, worker_frame, Bricked, Phases, ROOT};
use crate::cmd::bench_composite::Args;
use crate::cmd::common::parse_size;
use crate::cmd::common::Compositing;
use crate::output::{markdown_table, split_list, write_json};
use anyhow::Result;
use mpi::collective::SystemOperation;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use render_backend::{sortlast, RenderSettings};
use reprojection::{Camera, Viewport};
use std::time::Duration;

/// One size's figures, as `interfaces.md` names them.
#[derive(serde::Serialize)]
struct Run {
    ranks: u32,
    /// How the ranks composite: direct-send or binary-swap.
    method: &'static str,
    width: u32,
    height: u32,
    /// Median over the timed frames.
    render_ms: f64,
    composite_ms: f64,
    /// Rank 0's whole frame: the slowest parts, the barrier and the composite.
    frame_ms: f64,
    /// Mean over the ranks that send (0 with one rank), per frame.
    bytes_sent_per_rank: f64,
    /// The largest peak resident set (VmHWM) of any rank, at the end of the size.
    peak_rss_bytes_per_rank: u64,
    /// Every rank's peak, rank 0 first.
    peak_rss_bytes_by_rank: Vec<u64>,
    ask_rounds: u32,
}

#[derive(serde::Serialize)]
struct Report {
    volume: String,
    tf: String,
    dims: [usize; 3],
    runs: Vec<Run>,
    machine: crate::machine::Machine,
    version: &'static str,
}

pub fn run(a: &Args) -> Result<()> {
    super::run_or_abort(|world| bench(a, world))
}

fn bench(a: &Args, world: &SimpleCommunicator) -> Result<()> {
    let (rank, n) = (world.rank() as usize, world.size() as usize);
    let settings = RenderSettings { heuristic: a.heuristic.resolve(&a.scene.tf).0, ..Default::default() };
    sortlast::check_settings(&settings)?;
    let backend = super::BrickBackend::from_args(&a.backend)?;
    let (b, tf) = Bricked::open_scene(world, &a.scene.volume, &a.scene.tf, a.scene.max_volume_mb, &settings)?;
    let b = b.with_backend(backend);
    let lut = settings.lut(&tf);
    let caster = b.caster(&lut, &settings);
    let sizes = split_list(&a.sizes).iter().map(|s| parse_size(s)).collect::<Result<Vec<_>>>()?;
    let mut runs = vec![];
    for ((w, h), &method) in sizes.iter().flat_map(|s| a.compositing.iter().map(move |m| (*s, m))) {
        let camera = Camera::orbit(b.geometry.bounding_radius(), 30.0, 20.0, 0.0, 1.0, 45.0, Viewport::new(w, h));
        let (mut render, mut composite, mut frame, mut bytes, mut rounds) = (vec![], vec![], vec![], 0u64, 0);
        for i in 0..=a.frames {
            polled_barrier(world);
            let start = std::time::Instant::now();
            // (this rank's parts ms, bytes it sent (direct send: rank 0's received), rank 0's
            // composite ms and ask rounds)
            let (mine, sent, root) = match method {
                Compositing::DirectSend if rank == ROOT as usize => {
                    let c = root_frame(world, &b, &*caster, &camera, &settings, Duration::MAX, Phases::Separate)?;
                    // What rank 0 received is what the others sent (parts and answers).
                    (c.render_ms, c.bytes_received.iter().sum(), Some((c.composite_ms, c.rounds)))
                }
                Compositing::DirectSend => (worker_frame(world, &*caster, &camera, Phases::Separate)?, 0, None),
                Compositing::BinarySwap => {
                    let sw = swap_frame(world, &b, &*caster, &camera, &settings, Duration::MAX, Phases::Separate)?;
                    (sw.render_ms, sw.bytes_sent, sw.out.map(|_| (sw.composite_ms, 0)))
                }
            };
            let whole = start.elapsed().as_secs_f64() * 1e3;
            // The ranks done first wait here, not spinning in the reductions while rank 0
            // composites.
            polled_barrier(world);
            // A rank's render time is its parts, without the asks it answered later; the
            // slowest rank sets the pace.
            let (mut slowest, mut all_sent) = (0f64, 0u64);
            world.all_reduce_into(&mine, &mut slowest, SystemOperation::max());
            world.all_reduce_into(&sent, &mut all_sent, SystemOperation::sum());
            if let (Some((ms, r)), true) = (root, i > 0) {
                render.push(slowest);
                composite.push(ms);
                frame.push(whole);
                bytes += all_sent;
                rounds = rounds.max(r);
            }
        }
        let peak = peak_rss();
        let mut peaks = vec![0u64; n];
        let root = world.process_at_rank(ROOT);
        if rank == ROOT as usize {
            root.gather_into_root(&peak, &mut peaks[..]);
            // Under binary swap every rank sends (rank 0 its chain and halves too).
            let senders = if method == Compositing::BinarySwap { n } else { (n - 1).max(1) } as f64;
            runs.push(Run {
                ranks: a.ranks_label.unwrap_or(n as u32),
                method: method.name(),
                width: w,
                height: h,
                render_ms: median(&mut render),
                composite_ms: median(&mut composite),
                frame_ms: median(&mut frame),
                bytes_sent_per_rank: bytes as f64 / a.frames as f64 / senders,
                peak_rss_bytes_per_rank: peaks.iter().copied().max().unwrap_or(0),
                peak_rss_bytes_by_rank: peaks,
                ask_rounds: rounds,
            });
        } else {
            root.gather_into(&peak);
        }
    }
    if rank != ROOT as usize {
        return Ok(());
    }
    let rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            vec![
                r.ranks.to_string(),
                r.method.to_string(),
                format!("{}x{}", r.width, r.height),
                format!("{:.1}", r.render_ms),
                format!("{:.1}", r.composite_ms),
                format!("{:.1}", r.frame_ms),
                format!("{:.2}", r.bytes_sent_per_rank / 1e6),
                format!("{:.0}", r.peak_rss_bytes_per_rank as f64 / (1 << 20) as f64),
            ]
        })
        .collect();
    let header =
        ["ranks", "method", "size", "render ms", "composite ms", "frame ms", "MB sent/rank", "peak RSS MiB/rank"];
    print!("{}", markdown_table(&header, &rows));
    let report = Report {
        volume: a.scene.volume.clone(),
        tf: tf.name.clone(),
        dims: b.tree.dims,
        runs,
        machine: crate::machine::machine(),
        version: crate::machine::VERSION,
    };
    if let Some(p) = &a.json {
        write_json(p, &serde_json::to_value(&report)?)?;
    }
    Ok(())
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

/// This process's peak resident set (VmHWM), in bytes; 0 where /proc has none.
fn peak_rss() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kb = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok());
    kb.unwrap_or(0) * 1024
}
