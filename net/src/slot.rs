//! The latest-frame slot: the receiver stores, the display loads, neither waits.

use arc_swap::ArcSwapOption;
use reprojection::Frame25D;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Pairs a slot remembers, so that eyes from two servers can be matched under jitter.
const HISTORY: usize = 16;

/// A stereo (or mono) set of 2.5D frames rendered for one timestamp.
#[derive(Clone, Debug)]
pub struct FramePair {
    pub timestamp_ns: u64,
    /// The id of the request it answers (see [`crate::wire::RenderRequest::request`]).
    pub request: u64,
    pub eyes: Vec<Frame25D>,
    /// Server-side render and compress time per eye, ms.
    pub render_ms: Vec<f64>,
    pub compress_ms: Vec<f64>,
    /// When the client received it (client clock, ns).
    pub received_ns: u64,
    /// The time step both eyes show (a time-varying volume), else `None`.
    pub step: Option<u32>,
    /// Per eye, the pixels that hold content where the server sent only those (the crop);
    /// `None` for a whole frame. The display sizes its guard band from it.
    pub content: Vec<Option<reprojection::camera::ContentRect>>,
}

#[derive(Default)]
pub struct FrameSlot {
    latest: ArcSwapOption<FramePair>,
    count: AtomicU64,
    history: Mutex<VecDeque<Arc<FramePair>>>,
}

impl FrameSlot {
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    pub fn store(&self, pair: FramePair) {
        let pair = Arc::new(pair);
        if let Ok(mut h) = self.history.lock() {
            if h.len() == HISTORY {
                h.pop_front();
            }
            h.push_back(pair.clone());
        }
        self.latest.store(Some(pair));
        self.count.fetch_add(1, Ordering::Release);
    }

    /// The last few pairs, oldest first.
    pub fn recent(&self) -> Vec<Arc<FramePair>> {
        self.history.lock().map(|h| h.iter().cloned().collect()).unwrap_or_default()
    }

    /// The newest pair, without blocking.
    pub fn latest(&self) -> Option<Arc<FramePair>> {
        self.latest.load_full()
    }

    /// Pairs stored so far.
    pub fn received(&self) -> u64 {
        self.count.load(Ordering::Acquire)
    }
}

/// Two-server stereo: the newest request for which both slots (one per eye) hold a frame.
/// A match needs the same request id and the same timestamp, so it never mixes instants.
pub fn newest_common(left: &FrameSlot, right: &FrameSlot) -> Option<(Arc<FramePair>, Arc<FramePair>)> {
    let (l, r) = (left.recent(), right.recent());
    l.iter().rev().find_map(|a| r.iter().find(|b| same_instant(a, b)).map(|b| (a.clone(), b.clone())))
}

/// Whether two servers' pairs answer the same request.
pub fn same_instant(a: &FramePair, b: &FramePair) -> bool {
    a.request == b.request && a.timestamp_ns == b.timestamp_ns
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(ts: u64) -> FramePair {
        FramePair {
            timestamp_ns: ts,
            request: ts,
            eyes: vec![],
            render_ms: vec![],
            compress_ms: vec![],
            received_ns: 0,
            step: None,
            content: vec![],
        }
    }

    #[test]
    fn eyes_match_only_on_equal_requests() {
        let (l, r) = (FrameSlot::new(), FrameSlot::new());
        assert!(newest_common(&l, &r).is_none());
        for ts in [1, 2, 3, 5] {
            l.store(pair(ts));
        }
        for ts in [2, 4, 6] {
            r.store(pair(ts));
        }
        let (a, b) = newest_common(&l, &r).unwrap();
        assert_eq!((a.timestamp_ns, b.timestamp_ns), (2, 2));
        r.store(pair(5));
        assert_eq!(newest_common(&l, &r).unwrap().0.timestamp_ns, 5);
        // Same timestamp, another request: not the same instant.
        l.store(FramePair { request: 99, ..pair(7) });
        r.store(FramePair { request: 98, ..pair(7) });
        assert_eq!(newest_common(&l, &r).unwrap().0.timestamp_ns, 5);
    }
}
