//! The latest-frame slot: the receiver stores, the display loads, neither waits.

use arc_swap::ArcSwapOption;
use reprojection::Frame25D;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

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
}

impl FrameSlot {
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    pub fn store(&self, pair: FramePair) {
        self.latest.store(Some(Arc::new(pair)));
        self.count.fetch_add(1, Ordering::Release);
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
