//! Multi-layer frames: how a ray's compositing is cut into segments (`reprojection::Layer`).
//!
//! **The split rule: frame-wide slabs of depth, placed by 1D k-means.** A frame's rays are cut
//! at the same eye depths ([`Slabs`]), so a layer is one slab and its content moves smoothly
//! from pixel to pixel: each layer warps as one continuous translucent sheet. The depths come
//! from a probe's histogram of opacity over eye depth, cut greedily where the opacity-weighted
//! variance of depth drops most ([`greedy_split`]), where the two sides' means lie at least
//! [`MIN_APART_VOXELS`] apart. Measured against the other rules (`eval reproject`, 640×360,
//! mesh, 20°):
//! - cuts per ray (the same k-means on each ray's samples, [`Segmenter::finish`]) tore the
//!   layers wherever neighbouring rays cut differently (a shell starting, a chord growing past
//!   the split distance): 19.3 dB on nested-spheres with 2 layers against 25.0 with one; slabs
//!   with 4 layers: 26.8;
//! - cuts at transparent gaps tore along the seams where a gap opens: 21.6 dB on
//!   marschner-lobb `translucent` where one layer has 25.8 (slabs, 4 layers: 32.9);
//! - an absolute opacity budget per segment is rarely reached by translucent rays: 26.2 dB;
//! - equal shares of each ray's opacity cut one slab in half and put two slabs together.
//!
//! The first pass records each sample's contribution, and the segments are summed from them,
//! so no sample is taken twice.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

pub use reprojection::MAX_LAYERS;

/// Two segments' mean depths must lie this far apart (voxels) for a split: a slab or a shell
/// thinner than this stays one segment, so neighbouring rays through it agree on its layer.
pub const MIN_APART_VOXELS: f32 = 4.0;

/// How many layers a frame carries (`--layers N|auto`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum LayerCount {
    /// One layer: today's frame, with no layer buffers at all.
    #[default]
    One,
    Fixed(u8),
    /// Rendered with [`MAX_LAYERS`], then merged down per frame to the layers that carry
    /// material ([`reprojection::Frame25D::choose_layers`]).
    Auto,
}

impl LayerCount {
    /// The segments a ray may produce (1: no segmentation).
    pub fn max(self) -> usize {
        match self {
            LayerCount::One => 1,
            LayerCount::Fixed(k) => (k as usize).clamp(1, MAX_LAYERS),
            LayerCount::Auto => MAX_LAYERS,
        }
    }
}

impl fmt::Display for LayerCount {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LayerCount::One => f.write_str("1"),
            LayerCount::Fixed(k) => write!(f, "{k}"),
            LayerCount::Auto => f.write_str("auto"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("layers '{0}': expected 1 to {MAX_LAYERS}, or auto")]
pub struct BadLayerCount(pub String);

impl FromStr for LayerCount {
    type Err = BadLayerCount;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(LayerCount::Auto),
            _ => match s.parse::<u8>() {
                Ok(1) => Ok(LayerCount::One),
                Ok(k) if (2..=MAX_LAYERS as u8).contains(&k) => Ok(LayerCount::Fixed(k)),
                _ => Err(BadLayerCount(s.into())),
            },
        }
    }
}

/// One segment of a ray: its own premultiplied composite, and the ray parameters of its first
/// and last visible samples.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Segment {
    pub rgba: [f32; 4],
    pub front_t: f32,
    pub back_t: f32,
}

/// A ray's segments, front to back.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Segments {
    pub n: usize,
    pub seg: [Segment; MAX_LAYERS],
}

impl Segments {
    pub fn as_slice(&self) -> &[Segment] {
        &self.seg[..self.n]
    }
}

/// Cuts a ray into segments of equal shares of its total opacity, from the contributions it
/// composited (the module's split rule).
#[derive(Default)]
pub struct Segmenter {
    /// Per composited sample: t, its premultiplied contribution to the ray's color (already
    /// dimmed by what lies in front) and its weight (the opacity it adds).
    contrib: Vec<(f32, [f32; 3], f32)>,
}

impl Segmenter {
    pub fn clear(&mut self) {
        self.contrib.clear();
    }

    /// A composited sample at `t` that added weight `w` (= transmittance × opacity) and color
    /// `w · rgb` to the ray.
    #[inline]
    pub fn push(&mut self, t: f32, rgb: [f32; 3], w: f32) {
        if w > 0.0 {
            self.contrib.push((t, [w * rgb[0], w * rgb[1], w * rgb[2]], w));
        }
    }

    /// Up to `max` segments cut where this ray's contributions best fit single depths
    /// ([`greedy_split`] over t). Kept for a ray on its own; frames cut every ray at the same
    /// depths ([`Segmenter::finish_slabs`]).
    pub fn finish(&self, max: usize, min_apart: f32) -> Segments {
        let c = &self.contrib;
        let xs: Vec<f64> = c.iter().map(|c| c.0 as f64).collect();
        let ws: Vec<f64> = c.iter().map(|c| c.2 as f64).collect();
        let mut out = Segments::default();
        let mut before = 0f32;
        for (i, j) in greedy_split(&xs, &ws, max.clamp(1, MAX_LAYERS), min_apart as f64) {
            let seg = self.gather(i..j);
            out.seg[out.n] = local(seg, before);
            before += seg.rgba[3];
            out.n += 1;
        }
        out
    }

    /// One segment per slab of `slabs` (so a layer is the same slab of depth on every ray of
    /// the frame), absent (zero) where the ray has nothing in it. `eye_depth` maps t to the
    /// depth slabs are cut in.
    pub fn finish_slabs(&self, slabs: &Slabs, eye_depth: impl Fn(f32) -> f32) -> Segments {
        let mut out = Segments { n: slabs.bounds.len() + 1, ..Default::default() };
        let (mut i, mut before) = (0, 0f32);
        for (k, seg) in out.seg.iter_mut().enumerate().take(slabs.bounds.len() + 1) {
            let end = slabs.bounds.get(k).copied().unwrap_or(f32::INFINITY);
            let start = i;
            while i < self.contrib.len() && eye_depth(self.contrib[i].0) < end {
                i += 1;
            }
            if i > start {
                let s = self.gather(start..i);
                *seg = local(s, before);
                before += s.rgba[3];
            }
        }
        out
    }

    /// The contributions `r` summed: color and opacity as they add to the ray.
    fn gather(&self, r: std::ops::Range<usize>) -> Segment {
        let c = &self.contrib[r];
        let mut seg = Segment { rgba: [0.0; 4], front_t: c[0].0, back_t: c[c.len() - 1].0 };
        for &(_, rgb, w) in c {
            for k in 0..3 {
                seg.rgba[k] += rgb[k];
            }
            seg.rgba[3] += w;
        }
        seg
    }

    /// Adds this ray's contributions to a histogram of `eye_depth` over `[lo, hi)`.
    pub fn add_to(&self, hist: &mut [f64], lo: f32, hi: f32, eye_depth: impl Fn(f32) -> f32) {
        let n = hist.len();
        for &(t, _, w) in &self.contrib {
            let b = ((eye_depth(t) - lo) / (hi - lo) * n as f32).floor();
            hist[(b.max(0.0) as usize).min(n - 1)] += w as f64;
        }
    }
}

/// Where a frame's layers are cut: eye depths (ascending), the same for every ray.
#[derive(Clone, Debug, PartialEq)]
pub struct Slabs {
    pub bounds: Vec<f32>,
}

/// Where a layered frame's probe bins the frame's opacity: `bins` bins of eye depth (along
/// `axis`) over `[lo, hi)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeBins {
    pub axis: DepthAxis,
    pub lo: f32,
    pub hi: f32,
    pub bins: usize,
}

/// Eye depth (distance along the view axis) of object-space points: one row of the model-view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthAxis(pub [f32; 4]);

impl DepthAxis {
    pub fn of(camera: &reprojection::Camera) -> Self {
        let v = camera.view;
        Self([-v.x_axis.z as f32, -v.y_axis.z as f32, -v.z_axis.z as f32, -v.w_axis.z as f32])
    }

    #[inline]
    pub fn depth(&self, p: [f32; 3]) -> f32 {
        self.0[0] * p[0] + self.0[1] * p[1] + self.0[2] * p[2] + self.0[3]
    }
}

/// How the reference tracer cuts rays into segments for a layered frame.
pub enum Cut<'a> {
    /// Each ray on its own ([`Segmenter::finish`]).
    PerRay,
    /// Every ray at the frame's slabs.
    Slabs(DepthAxis, &'a Slabs),
    /// A probe: add each ray's opacity over eye depth `[lo, hi)` to the histogram, cut nothing.
    Histogram(DepthAxis, f32, f32, &'a std::sync::Mutex<Vec<f64>>),
}

impl Slabs {
    /// The bounds a caster cuts at: at most [`MAX_LAYERS`] − 1 of them.
    pub fn cut_bounds(&self) -> &[f32] {
        &self.bounds[..self.bounds.len().min(MAX_LAYERS - 1)]
    }

    /// From a histogram of opacity over eye depth (bins over `[lo, hi)`): the cuts of
    /// [`greedy_split`] over the bins' centres, at bin edges.
    pub fn from_histogram(hist: &[f64], lo: f32, hi: f32, max: usize, min_apart: f32) -> Self {
        let width = (hi - lo) as f64 / hist.len() as f64;
        let xs: Vec<f64> = (0..hist.len()).map(|b| lo as f64 + (b as f64 + 0.5) * width).collect();
        let ranges = greedy_split(&xs, hist, max.clamp(1, MAX_LAYERS), min_apart as f64);
        Self { bounds: ranges.iter().skip(1).map(|&(i, _)| (lo as f64 + i as f64 * width) as f32).collect() }
    }
}

/// Cuts the weighted points `(xs, ws)` (sorted by x) into at most `max` runs, greedily: each time
/// at the point that most lowers the weighted variance of x (1D k-means, one split at a time),
/// where the two halves' mean x lie at least `min_apart` apart. Returns index ranges in order.
pub fn greedy_split(xs: &[f64], ws: &[f64], max: usize, min_apart: f64) -> Vec<(usize, usize)> {
    if xs.is_empty() {
        return Vec::new();
    }
    // Prefix sums of w, w·x and w·x².
    let mut pre = Vec::with_capacity(xs.len() + 1);
    pre.push([0f64; 3]);
    for (&x, &w) in xs.iter().zip(ws) {
        let [a, b, q] = *pre.last().expect("seeded");
        pre.push([a + w, b + w * x, q + w * x * x]);
    }
    let moments = |i: usize, j: usize| {
        let (p, q) = (pre[i], pre[j]);
        (q[0] - p[0], q[1] - p[1], q[2] - p[2])
    };
    let sse = |i: usize, j: usize| {
        let (w, m1, m2) = moments(i, j);
        if w <= 0.0 {
            0.0
        } else {
            (m2 - m1 * m1 / w).max(0.0)
        }
    };
    let mean = |i: usize, j: usize| {
        let (w, m1, _) = moments(i, j);
        (w > 0.0).then(|| m1 / w)
    };
    let mut ranges = vec![(0usize, xs.len())];
    while ranges.len() < max {
        let mut best: Option<(f64, usize, usize)> = None;
        for (r, &(i, j)) in ranges.iter().enumerate() {
            let whole = sse(i, j);
            for s in i + 1..j {
                let (Some(a), Some(b)) = (mean(i, s), mean(s, j)) else { continue };
                let gain = whole - sse(i, s) - sse(s, j);
                if b - a >= min_apart && best.is_none_or(|x| gain > x.0) {
                    best = Some((gain, r, s));
                }
            }
        }
        let Some((_, r, s)) = best else { break };
        let (i, j) = ranges[r];
        ranges[r] = (i, s);
        ranges.insert(r + 1, (s, j));
    }
    ranges
}

/// A segment's color on its own: what it added to the ray, over the transmittance in front.
fn local(mut s: Segment, acc_before: f32) -> Segment {
    let t = (1.0 - acc_before).max(1e-6);
    for c in &mut s.rgba {
        *c = (*c / t).min(1.0);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two clusters of samples 10 units apart split between them, whatever their opacities;
    /// the segments' colors composite back to the ray's; one thin cluster stays one segment.
    #[test]
    fn segments_split_where_depth_clusters_and_composite_back() {
        let mut s = Segmenter::default();
        let (mut acc, mut rgb) = (0f32, [0f32; 3]);
        for (t, a, c) in [(1.0, 0.3, 1.0), (1.5, 0.2, 0.8), (2.0, 0.1, 0.9), (11.0, 0.5, 0.2), (11.5, 0.4, 0.1)] {
            let w = (1.0 - acc) * a;
            s.push(t, [c, c, c], w);
            rgb[0] += w * c;
            acc += w;
        }
        let seg = s.finish(2, 4.0);
        assert_eq!(seg.n, 2);
        // Cut at a fixed depth between the clusters, the same two segments.
        let slabs = s.finish_slabs(&Slabs { bounds: vec![6.0] }, |t| t);
        assert_eq!(slabs, seg);
        assert_eq!(
            (seg.seg[0].front_t, seg.seg[0].back_t, seg.seg[1].front_t, seg.seg[1].back_t),
            (1.0, 2.0, 11.0, 11.5)
        );
        let (a0, a1) = (seg.seg[0].rgba[3], seg.seg[1].rgba[3]);
        assert!(((a0 + (1.0 - a0) * a1) - acc).abs() < 1e-6);
        let r = seg.seg[0].rgba[0] + (1.0 - a0) * seg.seg[1].rgba[0];
        assert!((r - rgb[0]).abs() < 1e-6, "{r} against {}", rgb[0]);
        let thin = s.finish(2, 20.0);
        assert_eq!(thin.n, 1);
        assert!((thin.seg[0].rgba[3] - acc).abs() < 1e-6);
    }

    #[test]
    fn layer_counts_parse() {
        assert_eq!("1".parse::<LayerCount>().unwrap(), LayerCount::One);
        assert_eq!("3".parse::<LayerCount>().unwrap(), LayerCount::Fixed(3));
        assert_eq!("auto".parse::<LayerCount>().unwrap(), LayerCount::Auto);
        for bad in ["0", "9", "two", ""] {
            let e = bad.parse::<LayerCount>().unwrap_err().to_string();
            assert!(e.contains("expected 1 to 8, or auto"), "{e}");
        }
    }
}
