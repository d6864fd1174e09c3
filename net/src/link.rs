//! An in-process link simulator: latency, jitter and a bandwidth cap for one direction.
//!
//! A message sent at time t with b bytes starts transmitting when the link is free, occupies it
//! for b·8/bandwidth, and arrives `latency ± jitter` later — never before the previous message,
//! since the link stands for one ordered TCP stream.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LinkParams {
    pub latency_ms: f64,
    /// Jitter as a fraction of the latency (0.1 = ±10 %), uniform.
    pub jitter: f64,
    /// None: unlimited.
    pub bandwidth_mbit: Option<f64>,
}

impl LinkParams {
    pub const NONE: LinkParams = LinkParams { latency_ms: 0.0, jitter: 0.0, bandwidth_mbit: None };

    pub fn latency(ms: f64) -> Self {
        Self { latency_ms: ms, ..Self::NONE }
    }

    pub fn is_none(&self) -> bool {
        self.latency_ms <= 0.0 && self.bandwidth_mbit.is_none()
    }
}

struct State {
    params: Arc<Mutex<LinkParams>>,
    free_at: Instant,
    last_arrival: Instant,
    rng: fastrand::Rng,
}

impl State {
    fn arrival(&mut self, now: Instant, bytes: usize) -> Instant {
        let params = self.params.lock().map(|p| *p).unwrap_or(LinkParams::NONE);
        let start = now.max(self.free_at);
        let tx = match params.bandwidth_mbit {
            Some(mbit) if mbit > 0.0 => Duration::from_secs_f64(bytes as f64 * 8.0 / (mbit * 1e6)),
            _ => Duration::ZERO,
        };
        self.free_at = start + tx;
        let j = (self.rng.f64() * 2.0 - 1.0) * params.jitter;
        let latency = Duration::from_secs_f64((params.latency_ms * (1.0 + j)).max(0.0) * 1e-3);
        let arrival = (self.free_at + latency).max(self.last_arrival);
        self.last_arrival = arrival;
        arrival
    }
}

/// The sending end of a simulated link; items come out of the paired receiver at their arrival.
pub struct LinkSender<T> {
    state: Arc<Mutex<State>>,
    tx: mpsc::Sender<(Instant, T)>,
}

impl<T> Clone for LinkSender<T> {
    fn clone(&self) -> Self {
        Self { state: self.state.clone(), tx: self.tx.clone() }
    }
}

impl<T: Send + 'static> LinkSender<T> {
    /// Puts `item` of `bytes` on the link; waits only when `capacity` items are in flight.
    pub async fn send(&self, item: T, bytes: usize) -> Result<(), T> {
        let at = self.state.lock().map(|mut s| s.arrival(Instant::now(), bytes)).unwrap_or_else(|_| Instant::now());
        self.tx.send((at, item)).await.map_err(|e| e.0 .1)
    }
}

/// A link with at most `capacity` items in flight. Must be called inside a tokio runtime.
pub fn link<T: Send + 'static>(params: LinkParams, capacity: usize, seed: u64) -> (LinkSender<T>, mpsc::Receiver<T>) {
    link_shared(Arc::new(Mutex::new(params)), capacity, seed)
}

/// A link whose parameters can change while it runs (they apply to messages sent afterwards).
pub fn link_shared<T: Send + 'static>(
    params: Arc<Mutex<LinkParams>>,
    capacity: usize,
    seed: u64,
) -> (LinkSender<T>, mpsc::Receiver<T>) {
    let now = Instant::now();
    let state =
        Arc::new(Mutex::new(State { params, free_at: now, last_arrival: now, rng: fastrand::Rng::with_seed(seed) }));
    let (tx, mut rx) = mpsc::channel::<(Instant, T)>(capacity.max(1));
    let (out_tx, out_rx) = mpsc::channel::<T>(capacity.max(1));
    tokio::spawn(async move {
        while let Some((at, item)) = rx.recv().await {
            tokio::time::sleep_until(at.into()).await;
            if out_tx.send(item).await.is_err() {
                break;
            }
        }
    });
    (LinkSender { state, tx }, out_rx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn latency_and_bandwidth_delay_in_order() {
        let (tx, mut rx) = link::<u32>(LinkParams { latency_ms: 30.0, jitter: 0.1, bandwidth_mbit: Some(8.0) }, 8, 1);
        let t0 = Instant::now();
        for i in 0..3 {
            tx.send(i, 10_000).await.unwrap(); // 10 kB at 8 Mbit/s: 10 ms each
        }
        let mut got = Vec::new();
        for _ in 0..3 {
            got.push((rx.recv().await.unwrap(), t0.elapsed()));
        }
        assert_eq!(got.iter().map(|g| g.0).collect::<Vec<_>>(), [0, 1, 2]);
        // The last one: three transmissions (30 ms) plus at least 27 ms of latency.
        assert!(got[2].1 >= Duration::from_millis(56), "{:?}", got[2].1);
        assert!(got[0].1 >= Duration::from_millis(36), "{:?}", got[0].1);
    }
}
