//! The display's side of the network: its server connections, the request clock and stereo
//! matching (thesis 6.4).
//!
//! Every request gets an id. One server (mono, or both eyes in one request) is asked every
//! vsync and merges what queues up. Two servers (one per eye) run in lockstep: both get the
//! same id, and no new id goes out while the slower one has `depth` or more unanswered. Then
//! neither server has more than one request waiting, merges (which would make the two render
//! different instants) do not happen, and a slower or jittery server costs frame age, never a
//! matched pair.

use net::client::Client;
use net::slot::{newest_common, same_instant, FramePair};
use net::wire::{EyeView, RenderRequest};
use reprojection::{Camera, DepthHeuristic, Eye, Frame25D};
use serde::Serialize;
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

/// How far two eye-servers may run ahead of the slower one, in requests.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LockstepDepth {
    /// Found from what arrives: the deepest that keeps the two servers' newest frames within
    /// one request of each other (see [`AutoDepth`]).
    Auto,
    Fixed(u64),
}

impl std::str::FromStr for LockstepDepth {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            // Every vsync to both servers, as before the lockstep (for comparison).
            "off" => Ok(Self::Fixed(u64::MAX)),
            n => match n.parse::<u64>() {
                Ok(d) if (1..=64).contains(&d) => Ok(Self::Fixed(d)),
                _ => Err(format!("lockstep depth '{s}' must be auto, off or 1..=64")),
            },
        }
    }
}

/// One eye's frame: a pair that arrived, and which of its eyes.
#[derive(Clone, Debug)]
pub struct EyeFrame {
    pub pair: Arc<FramePair>,
    pub index: usize,
}

/// What identifies an eye's source frame in the frame log.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub struct EyeSource {
    pub timestamp: u64,
    pub request: u64,
    /// The time step shown (a time-varying volume).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub step: Option<u32>,
}

impl EyeFrame {
    pub fn frame(&self) -> &Frame25D {
        &self.pair.eyes[self.index]
    }

    pub fn source(&self) -> EyeSource {
        EyeSource { timestamp: self.pair.timestamp_ns, request: self.pair.request, step: self.pair.step }
    }
}

/// The frames a vsync shows: one (mono) or left and right of one instant.
#[derive(Clone, Debug)]
pub struct Matched {
    pub eyes: Vec<EyeFrame>,
    /// At most one request older than the newest any server delivered.
    pub fresh: bool,
}

/// Connections, request ids and matching for one display.
pub struct Session<'c> {
    clients: Vec<&'c Client>,
    stereo: bool,
    pub heuristic: DepthHeuristic,
    /// Lit frames, or unlit frames with normals (deferred shading).
    pub lighting: reprojection::Lighting,
    /// The time step requests ask for (a time-varying volume).
    pub step: Option<u64>,
    next_id: u64,
    depth: LockstepDepth,
    /// Ids sent and when (session clock), for the round trip.
    sent: VecDeque<(u64, Instant)>,
    /// Newest id seen per server, and the round trips measured (ms), newest last.
    seen: [u64; 2],
    rtt_ms: VecDeque<f64>,
    render_ms: [f64; 2],
    auto: AutoDepth,
    last: Option<Matched>,
    /// Vsyncs that found no matched pair newer than the last one shown.
    pub fallbacks: u64,
    /// Requests not sent because the lockstep depth was reached.
    pub held: u64,
    /// Two servers: ids each delivered lately, and the ids one delivered that the other never
    /// did (settled once both are well past them, so the sets stay small).
    delivered: [std::collections::BTreeSet<u64>; 2],
    pub unmatched: u64,
}

impl<'c> Session<'c> {
    /// `clients`: one server, or one per eye (left, right). `stereo`: both eyes per vsync.
    pub fn new(clients: Vec<&'c Client>, stereo: bool, heuristic: DepthHeuristic, depth: LockstepDepth) -> Self {
        assert!(matches!(clients.len(), 1 | 2), "one server, or one per eye");
        assert!(stereo || clients.len() == 1, "two servers are one per eye");
        Self {
            clients,
            stereo,
            heuristic,
            lighting: reprojection::Lighting::Server,
            step: None,
            next_id: 1,
            depth,
            sent: VecDeque::new(),
            seen: [0; 2],
            rtt_ms: VecDeque::new(),
            render_ms: [0.0; 2],
            auto: AutoDepth::default(),
            last: None,
            fallbacks: 0,
            held: 0,
            delivered: Default::default(),
            unmatched: 0,
        }
    }

    pub fn clients(&self) -> &[&'c Client] {
        &self.clients
    }

    /// The lockstep depth in force now (two servers), in requests.
    pub fn lockstep_depth(&self) -> u64 {
        match self.depth {
            LockstepDepth::Fixed(d) => d,
            LockstepDepth::Auto => self.auto.depth,
        }
    }

    /// Asks for `cams` (one per eye) at `timestamp_ns`; returns the id when a request went out.
    pub fn request(&mut self, timestamp_ns: u64, cams: &[Camera]) -> Option<u64> {
        let view = |eye, c: &Camera| EyeView { eye, view: c.view, proj: c.proj, viewport: c.viewport };
        let id = self.next_id;
        let req = |eyes| RenderRequest {
            timestamp_ns,
            request: id,
            eyes,
            heuristic: self.heuristic,
            lighting: self.lighting,
            acked: Vec::new(),
            step: self.step,
        };
        match (self.clients.as_slice(), cams) {
            ([one], [c]) => one.request(req(vec![view(Eye::Mono, c)])),
            ([one], [l, r]) => one.request(req(vec![view(Eye::Left, l), view(Eye::Right, r)])),
            ([lc, rc], [l, r]) => {
                let behind = self.seen[0].min(self.seen[1]);
                if (id - 1).saturating_sub(behind) >= self.lockstep_depth() {
                    self.held += 1;
                    return None;
                }
                lc.request(req(vec![view(Eye::Left, l)]));
                rc.request(req(vec![view(Eye::Right, r)]));
            }
            _ => panic!("{} cameras for {} servers", cams.len(), self.clients.len()),
        }
        self.sent.push_back((id, Instant::now()));
        if self.sent.len() > 256 {
            self.sent.pop_front();
        }
        self.next_id += 1;
        Some(id)
    }

    /// Notes what each server delivered since the last call: ids, round trips, render times.
    fn observe(&mut self) {
        for (e, c) in self.clients.iter().enumerate() {
            let Some(p) = c.slot().latest() else { continue };
            if p.request > self.seen[e] {
                self.seen[e] = p.request;
                if let Some((_, at)) = self.sent.iter().find(|(id, _)| *id == p.request) {
                    self.rtt_ms.push_back(at.elapsed().as_secs_f64() * 1e3);
                    if self.rtt_ms.len() > 64 {
                        self.rtt_ms.pop_front();
                    }
                }
                self.render_ms[e] = p.render_ms.iter().sum();
                if self.clients.len() == 2 {
                    self.delivered[e].extend(c.slot().recent().iter().map(|p| p.request));
                }
            }
        }
        if self.clients.len() == 2 {
            self.settle_unmatched();
        }
    }

    /// Ids below both servers' newest by more than a slot's history can no longer arrive.
    fn settle_unmatched(&mut self) {
        let settled = self.seen[0].min(self.seen[1]).saturating_sub(64);
        let [a, b] = &mut self.delivered;
        let (old_a, old_b) = (a.split_off(&settled), b.split_off(&settled));
        let (done_a, done_b) = (std::mem::replace(a, old_a), std::mem::replace(b, old_b));
        self.unmatched += done_a.symmetric_difference(&done_b).count() as u64;
    }

    /// Ids one server delivered that the other did not: settled ones, and those still open.
    pub fn unmatched_pairs(&self) -> u64 {
        self.unmatched + self.delivered[0].symmetric_difference(&self.delivered[1]).count() as u64
    }

    /// The round trip request → pair found, smoothed over the last arrivals, ms.
    pub fn round_trip_ms(&self) -> Option<f64> {
        let n = self.rtt_ms.len().min(16);
        (n > 0).then(|| self.rtt_ms.iter().rev().take(n).sum::<f64>() / n as f64)
    }

    /// The most requests in flight that can help: the unqueued round trip over the slower
    /// render time, plus one waiting. Deeper only queues (and ages frames).
    fn depth_cap(&self) -> u64 {
        let rtt = self.rtt_ms.iter().copied().fold(f64::INFINITY, f64::min);
        let render = self.render_ms[0].max(self.render_ms[1]).max(1.0);
        if rtt.is_finite() {
            ((rtt / render).ceil() as u64 + 1).clamp(2, 16)
        } else {
            2
        }
    }

    /// The frames [`Self::newest`] last returned.
    pub fn last(&self) -> Option<&Matched> {
        self.last.as_ref()
    }

    /// The newest frames to show: never waits, never mixes instants. When nothing newer
    /// matches, the last matched frames again (counted in `fallbacks`); `None` only before
    /// the first match.
    pub fn newest(&mut self) -> Option<Matched> {
        self.observe();
        let found = match (self.clients.as_slice(), self.stereo) {
            ([one], false) => one.slot().latest().map(|p| vec![EyeFrame { pair: p, index: 0 }]),
            ([one], true) => one.slot().latest().and_then(|p| {
                let l = p.eyes.iter().position(|f| f.eye == Eye::Left)?;
                let r = p.eyes.iter().position(|f| f.eye == Eye::Right)?;
                Some(vec![EyeFrame { pair: p.clone(), index: l }, EyeFrame { pair: p, index: r }])
            }),
            ([lc, rc], _) => newest_common(lc.slot(), rc.slot()).and_then(|(a, b)| {
                let l = a.eyes.iter().position(|f| f.eye == Eye::Left)?;
                let r = b.eyes.iter().position(|f| f.eye == Eye::Right)?;
                Some(vec![EyeFrame { pair: a, index: l }, EyeFrame { pair: b, index: r }])
            }),
            _ => None,
        };
        let newest_any = self.seen[0].max(self.seen[1]);
        match found {
            Some(eyes) if is_match(&eyes) => {
                let newer = self.last.as_ref().is_none_or(|m| eyes[0].pair.request >= m.eyes[0].pair.request);
                if newer {
                    let fresh = eyes[0].pair.request + 1 >= newest_any;
                    self.last = Some(Matched { eyes, fresh });
                }
            }
            _ => self.fallbacks += self.last.is_some() as u64,
        }
        let cap = self.depth_cap();
        let last = self.last.as_mut()?;
        last.fresh = last.eyes[0].pair.request + 1 >= newest_any;
        if self.clients.len() == 2 {
            self.auto.vsync(!last.fresh, cap);
        }
        Some(last.clone())
    }
}

/// Whether these eyes may be shown together: one eye, or two of the same instant. The one check
/// the stereo statistics rest on (its unit test shows a broken matcher failing it).
pub fn is_match(eyes: &[EyeFrame]) -> bool {
    match eyes {
        [_] => true,
        [l, r] => Arc::ptr_eq(&l.pair, &r.pair) || (same_instant(&l.pair, &r.pair) && l.pair.step == r.pair.step),
        _ => false,
    }
}

/// Automatic lockstep depth. A request waiting at the slower server while the faster one has
/// already answered it shows as a gap between the two servers' newest ids, and a gap of two
/// means the vsync shows a pair more than one request old. Neither server's render time says
/// when that starts (its send stage, its load and the links' jitter all count), so the depth
/// is found by probing, per window of vsyncs: one less when over 3 % of them were stale, one
/// more (up to the round-trip cap) when none were.
#[derive(Clone, Debug)]
pub struct AutoDepth {
    pub depth: u64,
    vsyncs: u32,
    stale: u32,
}

impl Default for AutoDepth {
    fn default() -> Self {
        Self { depth: 2, vsyncs: 0, stale: 0 }
    }
}

impl AutoDepth {
    const WINDOW: u32 = 120;

    /// One stereo vsync; `stale`: it showed a pair more than one request old.
    pub fn vsync(&mut self, stale: bool, cap: u64) {
        self.vsyncs += 1;
        self.stale += stale as u32;
        if self.vsyncs < Self::WINDOW {
            return;
        }
        if self.stale * 100 > 3 * Self::WINDOW {
            self.depth = (self.depth - 1).max(1);
        } else if self.stale == 0 && self.depth < cap {
            self.depth += 1;
        }
        (self.vsyncs, self.stale) = (0, 0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(request: u64, ts: u64) -> Arc<FramePair> {
        Arc::new(FramePair {
            timestamp_ns: ts,
            request,
            eyes: vec![],
            render_ms: vec![],
            compress_ms: vec![],
            received_ns: 0,
            step: None,
            content: vec![],
        })
    }

    fn frame(p: &Arc<FramePair>) -> EyeFrame {
        EyeFrame { pair: p.clone(), index: 0 }
    }

    /// The check the stereo counts rest on. A matcher that paired each server's newest frame
    /// (what a per-server "latest" would do) is caught by it.
    #[test]
    fn a_broken_matcher_fails_the_match_check() {
        let (a, b) = (pair(7, 700), pair(7, 700));
        assert!(is_match(&[frame(&a), frame(&b)]));
        // Newest of each server, different requests: refused.
        let (l, r) = (pair(8, 800), pair(9, 900));
        assert!(!is_match(&[frame(&l), frame(&r)]));
        // Same request id but another timestamp (a server that renumbers): refused.
        assert!(!is_match(&[frame(&pair(8, 800)), frame(&pair(8, 801))]));
        // Same instant, other time steps (a server that ignored the step asked for): refused.
        let at = |step| Arc::new(FramePair { step: Some(step), ..(*pair(8, 800)).clone() });
        assert!(is_match(&[frame(&at(3)), frame(&at(3))]));
        assert!(!is_match(&[frame(&at(3)), frame(&at(4))]));
        // And the frame log counts such a vsync as a mismatch.
        let rec = |l: &Arc<FramePair>, r: &Arc<FramePair>| super::super::log::FrameRecord {
            vsync: 0,
            t_ms: 0.0,
            shown: super::super::log::Shown::Left,
            missed: false,
            left: Some(frame(l).source()),
            right: Some(frame(r).source()),
            fresh: true,
            age_ms: vec![1.0],
            level: "mesh",
            warp_deg: None,
        };
        let st = super::super::log::stereo_stats(&[rec(&a, &b), rec(&l, &r)], true);
        assert_eq!(st.mismatches, 1);
        assert_eq!(st.matched_fraction, 0.5);
    }

    #[test]
    fn auto_depth_backs_off_when_stale_and_probes_up_to_the_cap() {
        let mut d = AutoDepth::default();
        let window = |d: &mut AutoDepth, stale: u32, cap: u64| {
            for k in 0..AutoDepth::WINDOW {
                d.vsync(k < stale, cap);
            }
        };
        for _ in 0..10 {
            window(&mut d, 0, 6);
        }
        assert_eq!(d.depth, 6, "grows to the cap, no further");
        window(&mut d, 3, 6); // 2.5 %: tolerated
        assert_eq!(d.depth, 6);
        window(&mut d, 5, 6); // 4 %: one less
        assert_eq!(d.depth, 5);
        for _ in 0..10 {
            window(&mut d, 60, 6);
        }
        assert_eq!(d.depth, 1, "never below one request in flight");
    }
}
