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
    pub eyes: Vec<Frame25D>,
    /// Server-side render and compress time per eye, ms.
    pub render_ms: Vec<f64>,
    pub compress_ms: Vec<f64>,
    /// When the client received it (client clock, ns).
    pub received_ns: u64,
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

/// Two-server stereo: the newest timestamp for which both slots (one per eye) hold a frame.
/// Never returns eyes of different timestamps.
pub fn newest_common(left: &FrameSlot, right: &FrameSlot) -> Option<(Arc<FramePair>, Arc<FramePair>)> {
    let (l, r) = (left.recent(), right.recent());
    l.iter().rev().find_map(|a| r.iter().find(|b| b.timestamp_ns == a.timestamp_ns).map(|b| (a.clone(), b.clone())))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(ts: u64) -> FramePair {
        FramePair { timestamp_ns: ts, eyes: vec![], render_ms: vec![], compress_ms: vec![], received_ns: 0 }
    }

    #[test]
    fn eyes_match_only_on_equal_timestamps() {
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
    }
}
