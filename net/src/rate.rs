//! Rate control: the server renders only what the link delivers, and shrinks pairs to fit a bit
//! budget.
//!
//! The client acknowledges each pair when it arrives, on its next request
//! (`RenderRequest::acked`), or alone (`Kind::Ack`) when no request comes for a while. From the
//! acks the server knows how many pairs are in flight, the rate they are delivered at, and the
//! round trip of an unqueued pair (the smallest seen recently). It renders a new pair only while fewer than
//! `window` are in flight:
//!
//! window = ⌈delivered pairs/s × min round trip × 1.25⌉ + 1, capped at [`MAX_WINDOW`],
//!
//! the link's bandwidth-delay product plus a little, as BBR sizes its congestion window (with a
//! gain of 2 instead of 1.25 until the link first queues, so it opens in a few round trips). The
//! gain lets the window grow while the link has room; once it is full, at most about one pair
//! waits in a queue, so frames stay fresh and what is rendered is delivered. Without this, a
//! server that renders faster than the link fills every buffer on the way, and the display
//! shows pairs a queue old.
//!
//! Quality follows a budget: `--max-mbit` where given, and the delivered rate while the link is
//! the limit (pairs queue on it: recent round trips exceed the unqueued one). When the pairs a target frame rate needs
//! exceed the budget, the next [`Level`] down is used: JPEG quality first (if the colour is
//! JPEG), then the render scale. Well under budget, it steps back up. A change waits for
//! [`HOLD`], so each level is measured before the next.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// Pairs in flight at most, whatever the estimate says.
pub const MAX_WINDOW: usize = 32;
/// Pairs in flight before the first ack, as TCP's initial window: a display at 90 Hz behind a
/// 150 ms round trip asks for 14 before the first answer comes, and a smaller window left it
/// showing stale frames for that first round trip (measured: the warp's p95 rose from 4.9° to
/// 6.2° over a 3 s run). On a slow link the surplus queues once, and the window then drains it.
pub const INITIAL_WINDOW: usize = 16;
/// Time between two level changes.
pub const HOLD: Duration = Duration::from_millis(750);
/// The delivery rate is measured over this much of the recent past.
const RATE_SPAN: Duration = Duration::from_secs(1);
/// Round-trip samples older than this no longer count for the minimum (a route may change).
const RTT_SPAN: Duration = Duration::from_secs(10);
/// A pair in flight this long (or 4 round trips, if longer) counts as lost.
const LOST_AFTER: Duration = Duration::from_secs(2);
/// Step up when the target rate's demand is under this share of the budget.
const UP_SHARE: f64 = 0.45;

/// What each pair is rendered and encoded at.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Level {
    /// JPEG quality, where the colour is JPEG; `None` is lossless.
    pub quality: Option<u8>,
    /// Render resolution as a fraction of the requested viewport, per side.
    pub scale: f64,
}

/// The ladder for a starting JPEG quality (`None`: lossless colour, so only the scale moves).
pub fn ladder(quality: Option<u8>) -> Vec<Level> {
    let scales = [1.0, 0.75, 0.5, 0.35, 0.25];
    match quality {
        None => scales.iter().map(|&scale| Level { quality: None, scale }).collect(),
        Some(q) => {
            let mut qs: Vec<u8> = [q, 70, 55, 40].into_iter().filter(|&x| x <= q).collect();
            qs.dedup();
            let floor = *qs.last().unwrap_or(&q);
            let mut v: Vec<Level> = qs.iter().map(|&q| Level { quality: Some(q), scale: 1.0 }).collect();
            v.extend(scales[1..].iter().map(|&scale| Level { quality: Some(floor), scale }));
            v
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RateConfig {
    /// The sending rate's cap, Mbit/s.
    pub max_mbit: Option<f64>,
    /// The pair rate that quality is traded for.
    pub target_fps: f64,
    /// `--color-codec auto`: lossless colour (snap) while the budget allows, JPEG below it.
    #[serde(default)]
    pub auto_color: bool,
}

/// What the controller knows now, for stats and reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RateSnapshot {
    pub in_flight: usize,
    pub window: usize,
    pub delivered_pairs_per_s: f64,
    pub delivered_mbit: f64,
    pub min_rtt_ms: f64,
    pub level: usize,
    pub quality: Option<u8>,
    pub scale: f64,
    pub link_limited: bool,
}

struct Sent {
    timestamp_ns: u64,
    bytes: usize,
    at: Instant,
}

pub struct RateControl {
    cfg: RateConfig,
    ladder: Vec<Level>,
    level: usize,
    changed_at: Instant,
    in_flight: VecDeque<Sent>,
    /// (arrival of the ack, bytes) over the last [`RATE_SPAN`].
    acked: VecDeque<(Instant, usize)>,
    rtts: VecDeque<(Instant, Duration)>,
    /// Mean bytes per pair at the current level (reset on a change).
    pair_bytes: Option<f64>,
    /// Smoothed round trip of recent pairs.
    srtt: Option<Duration>,
    /// Until the link first queues.
    startup: bool,
    /// When the window last held a render back, and when the last ack came.
    blocked_at: Option<Instant>,
    last_ack: Option<Instant>,
    /// The pacer: when the link (at `max_mbit`) is free for the next pair.
    free_at: Instant,
}

impl RateControl {
    pub fn new(cfg: RateConfig, quality: Option<u8>, now: Instant) -> Self {
        let mut ladder = ladder(quality);
        if cfg.auto_color && quality.is_some() {
            ladder.insert(0, Level { quality: None, scale: 1.0 });
        }
        Self {
            cfg,
            ladder,
            level: 0,
            changed_at: now,
            in_flight: VecDeque::new(),
            acked: VecDeque::new(),
            rtts: VecDeque::new(),
            pair_bytes: None,
            srtt: None,
            startup: true,
            blocked_at: None,
            last_ack: None,
            free_at: now,
        }
    }

    pub fn level(&self) -> Level {
        self.ladder[self.level]
    }

    fn min_rtt(&self) -> Option<Duration> {
        self.rtts.iter().map(|r| r.1).min()
    }

    /// Pairs and Mbit/s delivered over the last two round trips (¼ s to 1 s): short enough to
    /// follow the window as it opens, long enough to hold a few pairs.
    fn delivered(&self, now: Instant) -> (f64, f64) {
        let span = self.min_rtt().map_or(RATE_SPAN, |r| (r * 2).clamp(RATE_SPAN / 4, RATE_SPAN));
        let recent: Vec<&(Instant, usize)> =
            self.acked.iter().filter(|(t, _)| now.duration_since(*t) <= span).collect();
        let Some((first, _)) = recent.first() else { return (0.0, 0.0) };
        let secs = now.duration_since(*first).max(span / 4).as_secs_f64();
        let bytes: usize = recent.iter().map(|a| a.1).sum();
        (recent.len() as f64 / secs, bytes as f64 * 8.0 / secs / 1e6)
    }

    /// Pairs allowed in flight: the bandwidth-delay product with a gain of 2 until the link
    /// first queues (so the window opens in a few round trips, as BBR's startup does), 1.25
    /// after; [`INITIAL_WINDOW`] before the first ack.
    pub fn window(&self, now: Instant) -> usize {
        let (pairs, _) = self.delivered(now);
        let gain = if self.startup { 2.0 } else { 1.25 };
        match self.min_rtt() {
            Some(rtt) if pairs > 0.0 => ((pairs * rtt.as_secs_f64() * gain).ceil() as usize + 1).clamp(2, MAX_WINDOW),
            _ => INITIAL_WINDOW,
        }
    }

    /// Whether another pair may be rendered now.
    pub fn may_render(&mut self, now: Instant) -> bool {
        self.expire(now);
        let ok = self.in_flight.len() < self.window(now);
        if !ok {
            self.blocked_at = Some(now);
        }
        ok
    }

    /// Whether the link is the limit: the window held a render back within the last second,
    /// and pairs queue on the link, so recent round trips run over the unqueued one (by 20 % and
    /// 5 ms). Either alone misleads: a full window at the bandwidth-delay product is normal, and
    /// round trips also grow when the client, sharing cores with an in-process server, is slow
    /// to read (a renderer slower than the link never fills the window).
    pub fn link_limited(&self) -> bool {
        let held = self.blocked_at.is_some_and(|t| self.last_ack.is_some_and(|a| a.duration_since(t) < RATE_SPAN));
        let queued = match (self.srtt, self.min_rtt()) {
            (Some(s), Some(m)) => s > m.mul_f64(1.2) + Duration::from_millis(5),
            _ => false,
        };
        held && queued
    }

    /// How long to wait before sending `bytes` so the rate stays within `max_mbit`.
    pub fn pace(&mut self, bytes: usize, now: Instant) -> Duration {
        let Some(mbit) = self.cfg.max_mbit.filter(|m| *m > 0.0) else { return Duration::ZERO };
        let start = self.free_at.max(now);
        self.free_at = start + Duration::from_secs_f64(bytes as f64 * 8.0 / (mbit * 1e6));
        start - now
    }

    pub fn on_sent(&mut self, timestamp_ns: u64, bytes: usize, now: Instant) {
        self.in_flight.push_back(Sent { timestamp_ns, bytes, at: now });
        while self.in_flight.len() > MAX_WINDOW * 4 {
            self.in_flight.pop_front();
        }
        let b = bytes as f64;
        self.pair_bytes = Some(self.pair_bytes.map_or(b, |m| 0.8 * m + 0.2 * b));
        self.adapt(now);
    }

    /// An ack for the pair of `timestamp_ns`. Pairs sent before it and never acked are taken as
    /// lost. Returns false for an ack of no pair in flight (ignored).
    pub fn on_ack(&mut self, timestamp_ns: u64, now: Instant) -> bool {
        let Some(k) = self.in_flight.iter().position(|s| s.timestamp_ns == timestamp_ns) else { return false };
        let s = self.in_flight.drain(..=k).next_back().expect("k is in range");
        let rtt = now.duration_since(s.at);
        self.srtt = Some(self.srtt.map_or(rtt, |m| m.mul_f64(0.8) + rtt.mul_f64(0.2)));
        self.rtts.push_back((now, rtt));
        self.acked.push_back((now, s.bytes));
        self.last_ack = Some(now);
        self.expire(now);
        self.startup &= !self.link_limited();
        true
    }

    fn expire(&mut self, now: Instant) {
        // A pair unacked for this long is lost (or its client stopped acking): it must not hold
        // the window shut for ever.
        let lost_after = self.min_rtt().map_or(LOST_AFTER, |r| (r * 4).max(LOST_AFTER));
        while self.in_flight.front().is_some_and(|s| now.duration_since(s.at) > lost_after) {
            self.in_flight.pop_front();
        }
        while self.acked.front().is_some_and(|(t, _)| now.duration_since(*t) > RATE_SPAN) {
            self.acked.pop_front();
        }
        while self.rtts.len() > 1 && self.rtts.front().is_some_and(|(t, _)| now.duration_since(*t) > RTT_SPAN) {
            self.rtts.pop_front();
        }
    }

    /// The budget quality must fit: `max_mbit`, and the delivered rate when the link is the limit.
    fn budget_mbit(&self, now: Instant) -> Option<f64> {
        let link = self.link_limited().then(|| self.delivered(now).1).filter(|m| *m > 0.0);
        match (self.cfg.max_mbit, link) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    fn adapt(&mut self, now: Instant) {
        if now.duration_since(self.changed_at) < HOLD || self.cfg.target_fps <= 0.0 {
            return;
        }
        let Some(bytes) = self.pair_bytes else { return };
        let demand = bytes * 8.0 * self.cfg.target_fps / 1e6;
        // No budget (no cap, and the link has room): nothing holds quality down.
        let budget = self.budget_mbit(now).unwrap_or(f64::INFINITY);
        let next = if demand > budget && self.level + 1 < self.ladder.len() {
            self.level + 1
        } else if demand < UP_SHARE * budget && self.level > 0 {
            self.level - 1
        } else {
            return;
        };
        tracing::debug!("rate: {demand:.1} Mbit/s wanted, {budget:.1} allowed: level {} → {next}", self.level);
        self.level = next;
        self.changed_at = now;
        self.pair_bytes = None;
    }

    pub fn snapshot(&self, now: Instant) -> RateSnapshot {
        let (pairs, mbit) = self.delivered(now);
        let l = self.level();
        RateSnapshot {
            in_flight: self.in_flight.len(),
            window: self.window(now),
            delivered_pairs_per_s: pairs,
            delivered_mbit: mbit,
            min_rtt_ms: self.min_rtt().map_or(0.0, |d| d.as_secs_f64() * 1e3),
            level: self.level,
            quality: l.quality,
            scale: l.scale,
            link_limited: self.link_limited(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ladders_lower_quality_before_resolution() {
        let l = ladder(Some(85));
        assert_eq!(l[0], Level { quality: Some(85), scale: 1.0 });
        assert_eq!(l[3], Level { quality: Some(40), scale: 1.0 });
        assert!(l[4].scale < 1.0 && l[4].quality == Some(40));
        assert!(l.windows(2).all(|w| w[1].scale <= w[0].scale));
        assert!(ladder(None).iter().all(|l| l.quality.is_none()));
        assert_eq!(ladder(Some(30))[0].quality, Some(30), "a low start quality is not raised");
        // auto: lossless first, then the JPEG ladder.
        let cfg = RateConfig { max_mbit: None, target_fps: 30.0, auto_color: true };
        let rc = RateControl::new(cfg, Some(85), Instant::now());
        assert_eq!(rc.ladder[0], Level { quality: None, scale: 1.0 });
        assert_eq!(rc.ladder[1], Level { quality: Some(85), scale: 1.0 });
    }

    /// A simulated link of fixed rate and delay, driven in virtual time: the window converges on
    /// the bandwidth-delay product, so in-flight pairs stay near it and none piles up.
    #[test]
    fn the_window_tracks_the_bandwidth_delay_product() {
        let t0 = Instant::now();
        let mut rc = RateControl::new(RateConfig { max_mbit: None, target_fps: 0.0, auto_color: false }, None, t0);
        let (delay, tx) = (Duration::from_millis(100), Duration::from_millis(20)); // 50 pairs/s
        let mut link_free = t0;
        let mut arrivals: VecDeque<(Instant, u64)> = VecDeque::new();
        let mut now = t0;
        let mut ts = 0u64;
        let mut max_in_flight = 0;
        while now < t0 + Duration::from_secs(10) {
            while arrivals.front().is_some_and(|(t, _)| *t <= now) {
                let (_, id) = arrivals.pop_front().unwrap();
                assert!(rc.on_ack(id, now));
            }
            if rc.may_render(now) {
                ts += 1;
                rc.on_sent(ts, 100_000, now);
                link_free = link_free.max(now) + tx;
                arrivals.push_back((link_free + delay, ts));
            }
            if now > t0 + Duration::from_secs(3) {
                max_in_flight = max_in_flight.max(rc.snapshot(now).in_flight);
            }
            now += Duration::from_millis(2);
        }
        let s = rc.snapshot(now);
        // BDP: 50 pairs/s × 0.12 s = 6 pairs; the window adds 25 % and one.
        assert!((45.0..=55.0).contains(&s.delivered_pairs_per_s), "{s:?}");
        assert!((6..=10).contains(&s.window), "{s:?}");
        assert!(max_in_flight <= 10, "in flight {max_in_flight}");
        assert!((115.0..=160.0).contains(&s.min_rtt_ms), "{s:?}");
    }

    #[test]
    fn quality_steps_down_over_budget_and_back_up_under_it() {
        let t0 = Instant::now();
        let cfg = RateConfig { max_mbit: Some(20.0), target_fps: 30.0, auto_color: false };
        let mut rc = RateControl::new(cfg, Some(85), t0);
        let mut now = t0;
        // 200 kB pairs at 30/s want 48 Mbit/s: over 20, so it steps down, one level per hold.
        for k in 0..200u64 {
            now += Duration::from_millis(33);
            rc.on_sent(k, 200_000, now);
            rc.on_ack(k, now);
        }
        assert_eq!(rc.level, rc.ladder.len() - 1, "stepped to the bottom: {:?}", rc.snapshot(now));
        // Small pairs: 20 kB at 30/s is 4.8 Mbit/s, under 45 % of 20: back up.
        for k in 200..400u64 {
            now += Duration::from_millis(33);
            rc.on_sent(k, 20_000, now);
            rc.on_ack(k, now);
        }
        assert_eq!(rc.level, 0, "{:?}", rc.snapshot(now));
    }

    /// Without a cap: a link that queues (20 kB pairs at 2 Mbit/s: 80 ms each, 12 pairs/s) makes
    /// it step down until 30 pairs/s fit; a renderer slower than the link (no queue) does not.
    #[test]
    fn a_queueing_link_lowers_quality_and_a_slow_renderer_does_not() {
        let run = |tx_ms: u64, render_ms: u64| {
            let t0 = Instant::now();
            let mut rc =
                RateControl::new(RateConfig { max_mbit: None, target_fps: 30.0, auto_color: false }, Some(85), t0);
            let (mut now, mut link_free, mut next_render) = (t0, t0, t0);
            let mut arrivals: VecDeque<(Instant, u64)> = VecDeque::new();
            let mut ts = 0;
            while now < t0 + Duration::from_secs(6) {
                while arrivals.front().is_some_and(|(t, _)| *t <= now) {
                    rc.on_ack(arrivals.pop_front().unwrap().1, now);
                }
                if now >= next_render && rc.may_render(now) {
                    ts += 1;
                    // Pairs shrink with the level, as JPEG quality and scale would make them.
                    let bytes = (20_000.0 * rc.level().scale * rc.level().scale) as usize;
                    rc.on_sent(ts, bytes, now);
                    let tx = Duration::from_millis(tx_ms).mul_f64(bytes as f64 / 20_000.0);
                    link_free = link_free.max(now) + tx;
                    arrivals.push_back((link_free + Duration::from_millis(50), ts));
                    next_render = now + Duration::from_millis(render_ms);
                }
                now += Duration::from_millis(1);
            }
            rc.snapshot(now)
        };
        let queued = run(80, 5);
        assert!(queued.level > 0, "the link queues, and quality stayed: {queued:?}");
        let slow = run(5, 80);
        assert_eq!(slow.level, 0, "a slow renderer is not the link's fault: {slow:?}");
        assert!(!slow.link_limited);
    }

    #[test]
    fn pacing_keeps_the_rate_under_the_cap_and_stray_acks_are_ignored() {
        let t0 = Instant::now();
        let mut rc = RateControl::new(RateConfig { max_mbit: Some(8.0), target_fps: 0.0, auto_color: false }, None, t0);
        // 100 kB at 8 Mbit/s: 100 ms each; the third waits for the first two.
        assert_eq!(rc.pace(100_000, t0), Duration::ZERO);
        assert_eq!(rc.pace(100_000, t0), Duration::from_millis(100));
        assert_eq!(rc.pace(100_000, t0), Duration::from_millis(200));
        assert!(!rc.on_ack(42, t0), "an ack of nothing sent");
        rc.on_sent(1, 10, t0);
        rc.on_sent(2, 10, t0);
        assert!(rc.on_ack(2, t0 + Duration::from_millis(5)));
        assert_eq!(rc.snapshot(t0).in_flight, 0, "the unacked pair before an acked one is lost");
        // A client that stops acking does not close the window for ever.
        for k in 10..20 {
            rc.on_sent(k, 10, t0);
        }
        assert!(!rc.may_render(t0 + Duration::from_millis(10)));
        assert!(rc.may_render(t0 + Duration::from_secs(3)), "{:?}", rc.snapshot(t0));
    }
}
