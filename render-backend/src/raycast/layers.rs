//! Multi-layer frames: how a ray's compositing is cut into segments (`reprojection::Layer`).
//!
//! **The split rule: a fixed opacity budget, relative to the ray.** Segment i of k holds the
//! samples whose running opacity lies in (i/k, (i+1)/k] of the ray's total, so every ray with
//! material has k segments of equal opacity, and where the data is smooth the split depths
//! move smoothly from pixel to pixel: each layer warps as one continuous translucent sheet.
//! Measured against the other rules (`eval reproject`, 640×360, mesh, 2 layers, 20°):
//! - splitting at gaps (a transparent run after material) cut neighbouring rays differently
//!   wherever a gap opens or closes, and the sheets tore along those seams: 21.6 dB on
//!   marschner-lobb `translucent` where one layer has 25.8;
//! - an absolute budget per segment (1 − 0.05^(1/k)) is rarely reached by translucent rays,
//!   which then keep one segment: 26.2 dB, no better than one layer;
//! - the relative budget: 28.2 dB, with a sixth of one layer's holes.
//!
//! A change-of-color rule would need a threshold per TF, and tears like gaps do. The budget
//! needs the ray's total first: the first pass records each sample's contribution, and
//! [`Segmenter::finish`] cuts them, so no sample is taken twice.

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

    /// Up to `max` segments, cut where they best fit single depths: the ray's contributions
    /// are split greedily, each time the range and point that most reduce the opacity-weighted
    /// variance of depth (1D k-means over t, one split at a time). A split whose two halves'
    /// mean depths lie less than `min_apart` apart is not made: one surface stays one segment.
    pub fn finish(&self, max: usize, min_apart: f32) -> Segments {
        let max = max.clamp(1, MAX_LAYERS);
        let c = &self.contrib;
        let mut out = Segments::default();
        if c.is_empty() {
            return out;
        }
        // Prefix sums of w, w·t and w·t² (f64: t² sums over hundreds of samples).
        let mut pre = Vec::with_capacity(c.len() + 1);
        pre.push([0f64; 3]);
        for &(t, _, w) in c {
            let [a, b, q] = *pre.last().expect("seeded");
            let (t, w) = (t as f64, w as f64);
            pre.push([a + w, b + w * t, q + w * t * t]);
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
            m1 / w.max(1e-30)
        };
        let mut ranges = vec![(0usize, c.len())];
        while ranges.len() < max {
            let mut best: Option<(f64, usize, usize)> = None;
            for (r, &(i, j)) in ranges.iter().enumerate() {
                let whole = sse(i, j);
                for s in i + 1..j {
                    let gain = whole - sse(i, s) - sse(s, j);
                    let apart = (mean(s, j) - mean(i, s)) >= min_apart as f64;
                    if apart && best.is_none_or(|b| gain > b.0) {
                        best = Some((gain, r, s));
                    }
                }
            }
            let Some((_, r, s)) = best else { break };
            let (i, j) = ranges[r];
            ranges[r] = (i, s);
            ranges.insert(r + 1, (s, j));
        }
        for (i, j) in ranges {
            let mut seg = Segment { rgba: [0.0; 4], front_t: c[i].0, back_t: c[j - 1].0 };
            for &(_, rgb, w) in &c[i..j] {
                for k in 0..3 {
                    seg.rgba[k] += rgb[k];
                }
                seg.rgba[3] += w;
            }
            out.seg[out.n] = local(seg, pre[i][0] as f32);
            out.n += 1;
        }
        out
    }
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
        for bad in ["0", "5", "two", ""] {
            let e = bad.parse::<LayerCount>().unwrap_err().to_string();
            assert!(e.contains("expected 1 to 4, or auto"), "{e}");
        }
    }
}
