//! The 2.5D frame: RGBA8 color plus a quantized depth buffer, and everything needed to warp it.
//!
//! **Depth encoding.** A pixel's depth is window z (= NDC z, in [0, 1]) of the point the depth
//! heuristic picked. It is stored relative to the depth range `[a_near, a_far]` that the volume's
//! bounding box spans in this view, `d = (z − a_near) / (a_far − a_near)`, and quantized:
//! `q = 1 + round(d · (2^bits − 2))`. The value 0 is reserved for holes (rays that gathered no
//! opacity), so `d = (q − 1) / (2^bits − 2)`. A flat range (`a_near == a_far`) stores q = 1.

use crate::camera::{Camera, Viewport};
use crate::shading::Normals;
use glam::{DMat4, DVec3};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which eye a frame was rendered for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Eye {
    Mono,
    Left,
    Right,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DepthPrecision {
    Bits8,
    Bits16,
}

impl DepthPrecision {
    pub fn bits(self) -> u8 {
        match self {
            DepthPrecision::Bits8 => 8,
            DepthPrecision::Bits16 => 16,
        }
    }

    /// The largest stored code; codes 1..=max carry depth, 0 is a hole.
    pub fn max_code(self) -> u32 {
        match self {
            DepthPrecision::Bits8 => 255,
            DepthPrecision::Bits16 => 65535,
        }
    }

    /// Quantization steps across the depth range.
    pub fn steps(self) -> f64 {
        (self.max_code() - 1) as f64
    }

    /// Code for a normalized depth `d` ∈ [0, 1] (clamped; NaN maps to the near end).
    #[inline]
    pub fn quantize(self, d: f64) -> u16 {
        let d = if d.is_nan() { 0.0 } else { d.clamp(0.0, 1.0) };
        (1.0 + (d * self.steps()).round()) as u16
    }

    /// Normalized depth of a code, or `None` for a hole.
    #[inline]
    pub fn dequantize(self, q: u16) -> Option<f64> {
        (q != 0).then(|| (q as f64 - 1.0) / self.steps())
    }
}

/// The window-z interval `[a_near, a_far]` that the volume spans in one view.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthRange {
    pub near: f64,
    pub far: f64,
}

impl DepthRange {
    /// The range spanned by the box `[lo, hi]` under `view_proj`, clamped to the clip range [0, 1].
    /// Window z is monotonic in eye-space depth, so the extremes lie at corners; a corner behind
    /// the near plane pulls `a_near` to 0. `None` when the whole box is behind the eye.
    pub fn of_box(view_proj: &DMat4, lo: DVec3, hi: DVec3) -> Option<Self> {
        let (mut near, mut far, mut any_front) = (f64::INFINITY, f64::NEG_INFINITY, false);
        for i in 0..8 {
            let c = DVec3::new(
                if i & 1 == 0 { lo.x } else { hi.x },
                if i & 2 == 0 { lo.y } else { hi.y },
                if i & 4 == 0 { lo.z } else { hi.z },
            );
            let clip = *view_proj * c.extend(1.0);
            if clip.w <= 0.0 || clip.z < 0.0 {
                near = 0.0;
                continue;
            }
            any_front = true;
            let z = clip.z / clip.w;
            near = near.min(z);
            far = far.max(z);
        }
        any_front.then(|| Self { near: near.clamp(0.0, 1.0), far: far.clamp(0.0, 1.0) })
    }

    /// Window z of a normalized depth: the inverse depth range map, a_near + d·(a_far − a_near).
    #[inline]
    pub fn window_z(&self, d: f64) -> f64 {
        self.near + d * (self.far - self.near)
    }

    /// Normalized depth of a window z (0 for a flat range).
    #[inline]
    pub fn normalize(&self, z: f64) -> f64 {
        let span = self.far - self.near;
        if span > 0.0 {
            (z - self.near) / span
        } else {
            0.0
        }
    }
}

/// Quantized depth, one code per pixel, row 0 on top.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum DepthBuffer {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

impl DepthBuffer {
    pub fn new(precision: DepthPrecision, len: usize) -> Self {
        match precision {
            DepthPrecision::Bits8 => DepthBuffer::U8(vec![0; len]),
            DepthPrecision::Bits16 => DepthBuffer::U16(vec![0; len]),
        }
    }

    pub fn precision(&self) -> DepthPrecision {
        match self {
            DepthBuffer::U8(_) => DepthPrecision::Bits8,
            DepthBuffer::U16(_) => DepthPrecision::Bits16,
        }
    }

    pub fn len(&self) -> usize {
        match self {
            DepthBuffer::U8(v) => v.len(),
            DepthBuffer::U16(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    #[inline]
    pub fn code(&self, i: usize) -> u16 {
        match self {
            DepthBuffer::U8(v) => v[i] as u16,
            DepthBuffer::U16(v) => v[i],
        }
    }

    #[inline]
    pub fn set_code(&mut self, i: usize, q: u16) {
        match self {
            DepthBuffer::U8(v) => v[i] = q as u8,
            DepthBuffer::U16(v) => v[i] = q,
        }
    }

    /// The least code that is not a hole and the largest: `(u16::MAX, 0)` for holes only.
    pub fn code_bounds(&self) -> (u16, u16) {
        fn bounds<C: Copy + Into<u16>>(v: &[C]) -> (u16, u16) {
            v.iter().map(|&c| c.into()).filter(|&c| c != 0).fold((u16::MAX, 0), |(lo, hi), c| (lo.min(c), hi.max(c)))
        }
        match self {
            DepthBuffer::U8(v) => bounds(v),
            DepthBuffer::U16(v) => bounds(v),
        }
    }

    /// Every code mapped through `table` (indexed by code, `precision().max_code() + 1` long)
    /// into a buffer of `to`'s codes.
    pub fn mapped(&self, to: DepthPrecision, table: &[u16]) -> DepthBuffer {
        assert!(table.len() > self.precision().max_code() as usize, "a table entry for every code");
        // One match per buffer, not per pixel.
        fn map<C: Copy + Into<usize>, T>(v: &[C], table: &[u16], cast: impl Fn(u16) -> T) -> Vec<T> {
            v.iter().map(|&c| cast(table[c.into()])).collect()
        }
        match (self, to) {
            (DepthBuffer::U8(v), DepthPrecision::Bits8) => DepthBuffer::U8(map(v, table, |q| q as u8)),
            (DepthBuffer::U8(v), DepthPrecision::Bits16) => DepthBuffer::U16(map(v, table, |q| q)),
            (DepthBuffer::U16(v), DepthPrecision::Bits8) => DepthBuffer::U8(map(v, table, |q| q as u8)),
            (DepthBuffer::U16(v), DepthPrecision::Bits16) => DepthBuffer::U16(map(v, table, |q| q)),
        }
    }

    /// Normalized depth at pixel `i`, `None` for a hole.
    #[inline]
    pub fn depth(&self, i: usize) -> Option<f64> {
        self.precision().dequantize(self.code(i))
    }

    pub fn is_hole(&self, i: usize) -> bool {
        self.code(i) == 0
    }
}

/// The depth heuristics of thesis 6.2.3: which point along a ray stands for the pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DepthHeuristic {
    /// The first non-transparent sample.
    Entry,
    /// The last non-transparent sample.
    Exit,
    /// The point midway between entry and exit.
    Midpoint,
    /// The sample of highest opacity.
    Peak,
    /// Where accumulated opacity reaches a fixed threshold (0.8).
    Threshold,
    /// The largest opacity change between neighbouring samples.
    Gradient,
    /// Two pass: where accumulated opacity reaches 0.8 × the ray's total opacity.
    RelativeThreshold,
    /// Two pass: where accumulated opacity reaches the mean of its values at entry and exit.
    EntryExitMean,
}

impl DepthHeuristic {
    pub const ALL: [DepthHeuristic; 8] = [
        DepthHeuristic::Entry,
        DepthHeuristic::Exit,
        DepthHeuristic::Midpoint,
        DepthHeuristic::Peak,
        DepthHeuristic::Threshold,
        DepthHeuristic::Gradient,
        DepthHeuristic::RelativeThreshold,
        DepthHeuristic::EntryExitMean,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DepthHeuristic::Entry => "entry",
            DepthHeuristic::Exit => "exit",
            DepthHeuristic::Midpoint => "midpoint",
            DepthHeuristic::Peak => "peak",
            DepthHeuristic::Threshold => "threshold",
            DepthHeuristic::Gradient => "gradient",
            DepthHeuristic::RelativeThreshold => "relative-threshold",
            DepthHeuristic::EntryExitMean => "entry-exit-mean",
        }
    }

    /// Whether its depth point is where the opacity reaches a target (a level, or one made
    /// from the ray's totals).
    pub fn crosses(self) -> bool {
        matches!(self, DepthHeuristic::Threshold) || self.is_two_pass()
    }

    /// Whether it needs the ray's total opacity first (a second pass).
    pub fn is_two_pass(self) -> bool {
        matches!(self, DepthHeuristic::RelativeThreshold | DepthHeuristic::EntryExitMean)
    }
}

impl fmt::Display for DepthHeuristic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, thiserror::Error)]
#[error("unknown depth heuristic '{0}' (expected one of: entry, exit, midpoint, peak, threshold, gradient, relative-threshold, entry-exit-mean)")]
pub struct UnknownHeuristic(pub String);

impl FromStr for DepthHeuristic {
    type Err = UnknownHeuristic;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|h| h.name() == s).ok_or_else(|| UnknownHeuristic(s.to_string()))
    }
}

/// How a frame's depth range and bits were chosen (`--depth-range content`, `--depth-bits
/// auto`): reported with the frame, so a user sees what `auto` did and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthChoice {
    /// Window-z spans of the volume's box and of the depths the frame holds.
    pub box_span: f64,
    pub content_span: f64,
    pub bits: u8,
    /// The largest eye-space distance between neighbouring 8-bit codes over the content (on the
    /// view axis, at its far end), in object units.
    pub step8: f64,
    /// What it was compared with: the ray caster's step, in object units.
    pub max_step: f64,
    pub why: String,
}

/// A 2.5D frame: what the render server sends and the display client warps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame25D {
    pub width: u32,
    pub height: u32,
    /// Premultiplied RGBA8, row 0 on top.
    pub color: Vec<u8>,
    pub depth: DepthBuffer,
    pub depth_range: DepthRange,
    /// Model-view the frame was rendered with (object → eye).
    pub view: DMat4,
    pub proj: DMat4,
    pub viewport: Viewport,
    pub eye: Eye,
    /// When the pose was sampled, in nanoseconds of the client's clock.
    pub timestamp_ns: u64,
    /// Deferred shading ([`crate::shading`]): the color is unlit, and the display lights it
    /// with these normals. `None`: the color is lit.
    #[serde(default)]
    pub normals: Option<Normals>,
    /// A multi-layer frame's layers, front to back ([`Layer`]); empty for a one-layer frame,
    /// which then costs nothing more. `color` stays the whole ray's composite and `depth` its
    /// heuristic's depth, so a display that warps one layer still shows the full image.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub layers: Vec<Layer>,
    /// What the server chose for this frame where it was asked to choose (`auto`), and why.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub why: Option<FrameChoices>,
}

/// A frame's automatic choices, reported with it (on the wire, and in the headless report).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameChoices {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layers: Option<LayerChoice>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<DepthChoice>,
}

/// Layers a frame may carry.
pub const MAX_LAYERS: usize = 8;

/// One layer of a multi-layer 2.5D frame (after Frey, Sadlo and Ertl 2013, volumetric depth
/// images): per pixel, the premultiplied color that one segment of the ray composites on its
/// own (not dimmed by the segments in front), and the window z where the segment starts and
/// ends, coded as the frame's depth. Code 0 in `front`: the ray has no such segment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Layer {
    pub color: Vec<u8>,
    pub front: DepthBuffer,
    pub back: DepthBuffer,
}

impl Layer {
    pub fn new(precision: DepthPrecision, len: usize) -> Self {
        Self {
            color: vec![0; len * 4],
            front: DepthBuffer::new(precision, len),
            back: DepthBuffer::new(precision, len),
        }
    }
}

/// Where the warp places a segment: at the midpoint of its two ends along the ray, in eye space
/// (not the mean of their window z, which under perspective lies nearer than the middle, by
/// 4 % of the segment for one 2 to 3 units from the eye).
#[derive(Clone, Copy, Debug)]
pub struct SegmentMid {
    /// Window z = −p22 − p23 / z_eye for a perspective projection (clip w = −z_eye).
    p22: f64,
    p23: f64,
    perspective: bool,
    range: DepthRange,
    steps: f64,
}

impl SegmentMid {
    pub fn of(frame: &Frame25D) -> Self {
        let p = frame.proj;
        Self {
            p22: p.z_axis.z,
            p23: p.w_axis.z,
            perspective: p.w_axis.w == 0.0 && p.z_axis.w == -1.0,
            range: frame.depth_range,
            steps: frame.depth.precision().steps(),
        }
    }

    /// Normalized depth of the middle of the segment between codes `front` and `back` (both
    /// non-zero).
    #[inline]
    pub fn d(&self, front: u16, back: u16) -> f32 {
        let z = |q: u16| self.range.window_z((q as f64 - 1.0) / self.steps);
        let (zf, zb) = (z(front), z(back.max(front)));
        let zm = if self.perspective {
            let eye = |z: f64| -self.p23 / (z + self.p22);
            let e = 0.5 * (eye(zf) + eye(zb));
            -self.p22 - self.p23 / e
        } else {
            0.5 * (zf + zb)
        };
        let d = self.range.normalize(zm);
        if d.is_finite() {
            d.clamp(0.0, 1.0) as f32
        } else {
            self.range.normalize(zf) as f32
        }
    }
}

/// A layered frame that breaks its own rules: refused by the wire, and by the reprojectors'
/// callers, with the first problem found.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LayerError {
    #[error("{0} layers, more than the cap of {MAX_LAYERS}")]
    TooMany(usize),
    #[error("layer {layer}: {what} holds {got} values where the frame has {want}")]
    Size { layer: usize, what: &'static str, got: usize, want: usize },
    #[error("layer {layer}: its depth precision differs from the frame's")]
    Precision { layer: usize },
    #[error("layer {layer}, pixel {pixel}: the segment ends (code {back}) before it starts (code {front})")]
    BackBeforeFront { layer: usize, pixel: usize, front: u16, back: u16 },
    #[error("layer {layer}, pixel {pixel}: the segment starts (code {front}) before the previous one ends (code {prev_back})")]
    Overlap { layer: usize, pixel: usize, front: u16, prev_back: u16 },
    #[error("layer {layer}, pixel {pixel}: color without a segment")]
    ColorInHole { layer: usize, pixel: usize },
}

/// How many layers a frame carries, and why (`--layers auto`): reported with the frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerChoice {
    pub layers: u8,
    /// Per layer index from the second: the share of covered pixels whose segment there adds
    /// at least [`SIGNIFICANT_LAYER`] of opacity to the composite.
    pub significant_share: Vec<f64>,
    pub why: String,
}

/// The opacity a segment must add to its pixel's composite to count for `--layers auto`.
pub const SIGNIFICANT_LAYER: f64 = 0.05;
/// The share of covered pixels on which the k-th segment must matter for `auto` to keep k.
/// Measured on the builtins and brainsmall: iso TFs 0 to 13 % (second crossings at
/// silhouettes), translucent 17 % (occluder) to 93 %.
pub const LAYER_SHARE: f64 = 0.15;
/// How far (normalized depth) a segment's middle must lie behind the previous one's to count
/// for `auto`: the reprojector's default mesh discontinuity, below which two depths warp as one
/// surface.
pub const DISTINCT_DEPTH: f64 = 0.04;

impl Frame25D {
    /// Re-quantizes a frame rendered with 16-bit codes over its box's depth range into the range
    /// its depths span. With `precision` `None` (auto) it keeps 8 bits when neighbouring 8-bit
    /// codes lie no further apart in eye space than `max_step` (the ray caster's step: its depth
    /// is known to a step, so finer codes add nothing), else 16. Holes stay holes; a frame of
    /// holes only keeps its range.
    pub fn fit_depth_range(&mut self, precision: Option<DepthPrecision>, max_step: f64) -> DepthChoice {
        let old = self.depth_range;
        let buffers = std::iter::once(&self.depth).chain(self.layers.iter().flat_map(|l| [&l.front, &l.back]));
        let (lo, hi) =
            buffers.map(DepthBuffer::code_bounds).fold((u16::MAX, 0), |(lo, hi), (l, h)| (lo.min(l), hi.max(h)));
        let src = self.depth.precision();
        let box_span = old.far - old.near;
        if hi == 0 {
            let bits = precision.unwrap_or(DepthPrecision::Bits8);
            self.requantize(old, bits);
            return DepthChoice {
                box_span,
                content_span: 0.0,
                bits: bits.bits(),
                step8: 0.0,
                max_step,
                why: "no depth in this frame".into(),
            };
        }
        let z = |c: u16| old.window_z(src.dequantize(c).unwrap_or(0.0));
        // Half a source code of slack each side, so the extremes survive the rounding.
        let half = box_span / src.steps() / 2.0;
        let range = DepthRange { near: (z(lo) - half).max(old.near), far: (z(hi) + half).min(old.far) };
        let step8 = self.eye_step(&range, DepthPrecision::Bits8);
        let (bits, why) = match precision {
            Some(p) => (p, format!("{} bits as asked", p.bits())),
            None if step8 <= max_step => (
                DepthPrecision::Bits8,
                format!("8 bits: neighbouring codes are {step8:.2e} apart at most, within the ray step {max_step:.2e}"),
            ),
            None => (
                DepthPrecision::Bits16,
                format!("16 bits: 8-bit codes would be {step8:.2e} apart, more than the ray step {max_step:.2e}"),
            ),
        };
        let content_span = range.far - range.near;
        self.requantize(range, bits);
        DepthChoice { box_span, content_span, bits: bits.bits(), step8, max_step, why }
    }

    fn requantize(&mut self, range: DepthRange, to: DepthPrecision) {
        let (old, src) = (self.depth_range, self.depth.precision());
        // A code's new code depends on the code alone: one table over the source's codes (65 536
        // at most) instead of f64 math per pixel (19 ms at 1080p against ~2 ms, measured).
        let table: Vec<u16> = (0..=src.max_code())
            .map(|q| src.dequantize(q as u16).map_or(0, |d| to.quantize(range.normalize(old.window_z(d)))))
            .collect();
        self.depth = self.depth.mapped(to, &table);
        for l in &mut self.layers {
            (l.front, l.back) = (l.front.mapped(to, &table), l.back.mapped(to, &table));
        }
        self.depth_range = range;
    }

    /// The eye-space distance between the last two codes of `range` at `precision`, on the view
    /// axis: where window z is coarsest in depth.
    fn eye_step(&self, range: &DepthRange, precision: DepthPrecision) -> f64 {
        let inv = self.proj.inverse();
        let eye_z = |z: f64| {
            let p = inv * glam::DVec4::new(0.0, 0.0, z, 1.0);
            (p.z / p.w).abs()
        };
        let dz = (range.far - range.near) / precision.steps();
        // Eye space is the model-view's: measure in object units through its scale.
        let scale = self.view.x_axis.truncate().length().max(1e-12);
        (eye_z(range.far) - eye_z(range.far - dz)).abs() / scale
    }

    /// An empty frame (all holes, transparent black) for a camera.
    pub fn empty(camera: &Camera, precision: DepthPrecision, depth_range: DepthRange) -> Self {
        let (w, h) = (camera.viewport.width(), camera.viewport.height());
        let n = w as usize * h as usize;
        Self {
            width: w,
            height: h,
            color: vec![0; n * 4],
            depth: DepthBuffer::new(precision, n),
            depth_range,
            view: camera.view,
            proj: camera.proj,
            viewport: camera.viewport,
            eye: Eye::Mono,
            timestamp_ns: 0,
            normals: None,
            layers: Vec::new(),
            why: None,
        }
    }

    /// Checks a layered frame's invariants: at most [`MAX_LAYERS`], every buffer the frame's
    /// size and precision, each segment's back not before its front, a pixel's segments in
    /// depth order (a layer may miss a pixel: layers are slabs of depth), no color in a hole.
    pub fn check_layers(&self) -> Result<(), LayerError> {
        if self.layers.len() > MAX_LAYERS {
            return Err(LayerError::TooMany(self.layers.len()));
        }
        let n = self.pixel_count();
        for (k, l) in self.layers.iter().enumerate() {
            for (what, got, want) in
                [("color", l.color.len(), 4 * n), ("front", l.front.len(), n), ("back", l.back.len(), n)]
            {
                if got != want {
                    return Err(LayerError::Size { layer: k, what, got, want });
                }
            }
            if l.front.precision() != self.depth.precision() || l.back.precision() != self.depth.precision() {
                return Err(LayerError::Precision { layer: k });
            }
        }
        for i in 0..n {
            let mut prev_back = 0u16;
            for (k, l) in self.layers.iter().enumerate() {
                let (front, back) = (l.front.code(i), l.back.code(i));
                if front == 0 {
                    if l.color[4 * i..4 * i + 4] != [0; 4] {
                        return Err(LayerError::ColorInHole { layer: k, pixel: i });
                    }
                    continue;
                }
                if back < front {
                    return Err(LayerError::BackBeforeFront { layer: k, pixel: i, front, back });
                }
                if front < prev_back {
                    return Err(LayerError::Overlap { layer: k, pixel: i, front, prev_back });
                }
                prev_back = back;
            }
        }
        Ok(())
    }

    /// Merges the layers from `k` on into layer `k − 1` (front to back, premultiplied "over"),
    /// so the frame keeps `k`; `k` ≤ 1 drops the layers (the composite is the color already).
    pub fn merge_layers(&mut self, k: usize) {
        if k <= 1 {
            self.layers.clear();
            return;
        }
        let n = self.pixel_count();
        while self.layers.len() > k {
            let back = self.layers.pop().expect("more than k");
            let front = self.layers.last_mut().expect("k ≥ 2");
            for i in 0..n {
                if back.front.code(i) == 0 {
                    continue;
                }
                if front.front.code(i) == 0 {
                    front.color[4 * i..4 * i + 4].copy_from_slice(&back.color[4 * i..4 * i + 4]);
                    front.front.set_code(i, back.front.code(i));
                    front.back.set_code(i, back.back.code(i));
                    continue;
                }
                let (f, b) = (&mut front.color[4 * i..4 * i + 4], &back.color[4 * i..4 * i + 4]);
                let t = 255 - f[3] as u32;
                for c in 0..4 {
                    f[c] = (f[c] as u32 + (t * b[c] as u32 + 127) / 255).min(255) as u8;
                }
                front.back.set_code(i, back.back.code(i));
            }
        }
    }

    /// `--layers auto`: keeps the layers up to the last one that matters on at least
    /// [`LAYER_SHARE`] of the covered pixels, and merges the rest into it (1: no layers). A
    /// segment matters when it adds at least [`SIGNIFICANT_LAYER`] of opacity to the composite
    /// and its middle lies at least [`DISTINCT_DEPTH`] behind the previous one's: nearer, the
    /// two warp as one surface anyway. An opaque TF stops its rays in a thin shell, so its
    /// segments lie within a voxel or two; translucent material spreads them out.
    pub fn choose_layers(&mut self) -> LayerChoice {
        let n = self.pixel_count();
        let mid = SegmentMid::of(self);
        let covered = (0..n).filter(|&i| self.layers.iter().any(|l| l.front.code(i) != 0)).count();
        let mut significant = vec![0usize; self.layers.len().saturating_sub(1)];
        for i in 0..n {
            let (mut transmit, mut prev_d) = (1.0, None);
            for (k, l) in self.layers.iter().enumerate() {
                if l.front.code(i) == 0 {
                    continue;
                }
                let a = l.color[4 * i + 3] as f64 / 255.0;
                let d = mid.d(l.front.code(i), l.back.code(i)) as f64;
                let apart = prev_d.is_some_and(|p: f64| d - p >= DISTINCT_DEPTH);
                if k > 0 && transmit * a >= SIGNIFICANT_LAYER && apart {
                    significant[k - 1] += 1;
                }
                transmit *= 1.0 - a;
                prev_d = Some(d);
            }
        }
        let share: Vec<f64> = significant.iter().map(|&c| c as f64 / covered.max(1) as f64).collect();
        let keep = 1 + share.iter().rposition(|&s| s >= LAYER_SHARE).map_or(0, |k| k + 1);
        let why = match keep {
            1 => format!(
                "1 layer: a later segment matters on {:.1} % of covered pixels at most, under {:.0} %",
                100.0 * share.iter().cloned().fold(0.0, f64::max),
                100.0 * LAYER_SHARE
            ),
            k => format!(
                "{k} layers: segment {k} matters on {:.1} % of covered pixels, at least {:.0} %",
                100.0 * share[k - 2],
                100.0 * LAYER_SHARE
            ),
        };
        self.merge_layers(keep);
        LayerChoice { layers: keep as u8, significant_share: share, why }
    }

    pub fn camera(&self) -> Camera {
        Camera { view: self.view, proj: self.proj, viewport: self.viewport }
    }

    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Fraction of pixels that carry depth.
    pub fn depth_coverage(&self) -> f64 {
        let n = self.pixel_count();
        let filled = (0..n).filter(|&i| !self.depth.is_hole(i)).count();
        filled as f64 / n.max(1) as f64
    }

    /// Window z of pixel `i`, `None` for a hole.
    pub fn window_z(&self, i: usize) -> Option<f64> {
        self.depth.depth(i).map(|d| self.depth_range.window_z(d))
    }

    /// Every `s`-th pixel in each direction: the same view through a viewport `s` times
    /// smaller, for a display that lowered its internal resolution (its warp cost follows the
    /// source's pixel count, not the target's). Nearest sampling: each kept pixel is at most
    /// half a full-resolution pixel from the small pixel's centre.
    pub fn downsample(&self, s: u32) -> Frame25D {
        let s = s.max(1);
        if s == 1 {
            return self.clone();
        }
        let vp = Viewport {
            l: self.viewport.l / s as f64,
            b: self.viewport.b / s as f64,
            w: self.viewport.w / s as f64,
            h: self.viewport.h / s as f64,
        };
        let (w, h) = ((self.width / s).max(1), (self.height / s).max(1));
        // The source pixel of each small pixel, in order.
        let src: Vec<usize> = (0..h)
            .flat_map(|j| {
                let sy = (j * s + s / 2).min(self.height - 1) as usize;
                (0..w).map(move |i| sy * self.width as usize + (i * s + s / 2).min(self.width - 1) as usize)
            })
            .collect();
        let color_of =
            |c: &[u8]| src.iter().flat_map(|&i| [c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]]).collect();
        let depth_of = |b: &DepthBuffer| {
            let mut o = DepthBuffer::new(b.precision(), src.len());
            for (k, &i) in src.iter().enumerate() {
                o.set_code(k, b.code(i));
            }
            o
        };
        let normals =
            self.normals.as_ref().map(|n| Normals { shading: n.shading, oct: src.iter().map(|&i| n.oct[i]).collect() });
        let layers = self
            .layers
            .iter()
            .map(|l| Layer { color: color_of(&l.color), front: depth_of(&l.front), back: depth_of(&l.back) })
            .collect();
        let (color, depth) = (color_of(&self.color), depth_of(&self.depth));
        Frame25D { width: w, height: h, color, depth, viewport: vp, normals, layers, ..self.clone_header() }
    }

    /// Everything but the pixel buffers.
    fn clone_header(&self) -> Frame25D {
        Frame25D {
            width: 0,
            height: 0,
            color: Vec::new(),
            depth: DepthBuffer::new(self.depth.precision(), 0),
            depth_range: self.depth_range,
            view: self.view,
            proj: self.proj,
            viewport: self.viewport,
            eye: self.eye,
            timestamp_ns: self.timestamp_ns,
            normals: None,
            layers: Vec::new(),
            why: self.why.clone(),
        }
    }
}

#[cfg(test)]
mod tests {

    /// A frame whose depths fill a fifth of its box's window-z span, at 16 bits.
    fn narrow_frame() -> (Frame25D, Vec<Option<f64>>) {
        let cam = Camera::orbit(1.0, 20.0, 10.0, 0.0, 1.0, 45.0, Viewport::new(64, 8));
        let range = DepthRange { near: 0.2, far: 0.9 };
        let mut f = Frame25D::empty(&cam, DepthPrecision::Bits16, range);
        let mut truth = Vec::new();
        for i in 0..f.pixel_count() {
            // Every 7th pixel a hole; the rest spread over window z 0.5 to 0.64.
            let z = (i % 7 != 0).then(|| 0.5 + 0.14 * (i as f64 * 0.618).fract());
            if let Some(z) = z {
                f.depth.set_code(i, DepthPrecision::Bits16.quantize(range.normalize(z)));
            }
            truth.push(z);
        }
        (f, truth)
    }

    fn worst_error(f: &Frame25D, truth: &[Option<f64>]) -> f64 {
        truth.iter().enumerate().map(|(i, z)| z.map_or(0.0, |z| (f.window_z(i).unwrap() - z).abs())).fold(0.0, f64::max)
    }

    /// The table `fit_depth_range` re-quantizes through gives each pixel the code the f64 chain
    /// (dequantize, window z over the old range, normalize over the new, quantize) gives it, bit
    /// for bit, from 16 and 8 bits to 16 and 8, holes included.
    #[test]
    fn refitting_through_the_code_table_is_the_per_pixel_f64_chain() {
        let cam = Camera::orbit(1.0, 20.0, 10.0, 0.0, 1.0, 45.0, Viewport::new(97, 31));
        let mut x = 7u32;
        for src in [DepthPrecision::Bits16, DepthPrecision::Bits8] {
            let mut f = Frame25D::empty(&cam, src, DepthRange { near: 0.25, far: 0.95 });
            for i in 0..f.pixel_count() {
                x = x.wrapping_mul(1664525).wrapping_add(1013904223);
                let c = if x >> 29 == 0 { 0 } else { 1 + (x >> 8) % (src.max_code() / 3) + src.max_code() / 4 };
                f.depth.set_code(i, c as u16);
            }
            for to in [DepthPrecision::Bits16, DepthPrecision::Bits8] {
                let mut fitted = f.clone();
                fitted.fit_depth_range(Some(to), 1.0);
                let (old, new) = (f.depth_range, fitted.depth_range);
                assert!(new.far - new.near < 0.5 * (old.far - old.near), "{src:?} → {to:?}: {new:?}");
                assert_eq!(fitted.depth.precision(), to);
                for i in 0..f.pixel_count() {
                    let want =
                        src.dequantize(f.depth.code(i)).map_or(0, |d| to.quantize(new.normalize(old.window_z(d))));
                    assert_eq!(fitted.depth.code(i), want, "{src:?} → {to:?}, pixel {i}");
                }
            }
        }
    }

    /// Fitted to its content, 8 bits go further: the worst window-z error is half an 8-bit step
    /// of the content's span (plus the 16-bit source's half step), five times finer than over
    /// the box. Holes stay holes.
    #[test]
    fn a_content_range_makes_8_bits_finer_and_keeps_holes() {
        let (f, truth) = narrow_frame();
        let mut boxed = f.clone();
        boxed.requantize(boxed.depth_range, DepthPrecision::Bits8);
        let mut fitted = f.clone();
        let c = fitted.fit_depth_range(Some(DepthPrecision::Bits8), 1.0);
        assert_eq!(c.bits, 8);
        assert!((c.content_span - 0.14).abs() < 1e-3 && (c.box_span - 0.7).abs() < 1e-12, "{c:?}");
        let src_half = 0.7 / 65534.0 / 2.0;
        let bound = c.content_span / 254.0 / 2.0 + 2.0 * src_half;
        let (e_fit, e_box) = (worst_error(&fitted, &truth), worst_error(&boxed, &truth));
        assert!(e_fit <= bound, "fitted error {e_fit:e} over its bound {bound:e}");
        assert!(e_fit * 4.0 < e_box, "fitted {e_fit:e} against box {e_box:e}");
        for (i, z) in truth.iter().enumerate() {
            assert_eq!(fitted.depth.is_hole(i), z.is_none(), "pixel {i}");
        }
    }

    /// `auto` keeps 8 bits when neighbouring codes are within the ray step, and takes 16 when
    /// they are not; a frame of holes only keeps its range.
    #[test]
    fn auto_depth_bits_follow_the_step() {
        let (f, _) = narrow_frame();
        let mut coarse = f.clone();
        let c = coarse.fit_depth_range(None, 1.0);
        assert_eq!((c.bits, coarse.depth.precision()), (8, DepthPrecision::Bits8), "{c:?}");
        let mut fine = f.clone();
        let c = fine.fit_depth_range(None, c.step8 / 2.0);
        assert_eq!((c.bits, fine.depth.precision()), (16, DepthPrecision::Bits16), "{c:?}");
        assert!(c.why.starts_with("16 bits"));
        let cam = Camera::orbit(1.0, 0.0, 0.0, 0.0, 1.0, 45.0, Viewport::new(4, 4));
        let range = DepthRange { near: 0.3, far: 0.6 };
        let mut empty = Frame25D::empty(&cam, DepthPrecision::Bits16, range);
        let c = empty.fit_depth_range(None, 1.0);
        assert_eq!((empty.depth_range, c.content_span), (range, 0.0));
        assert!((0..16).all(|i| empty.depth.is_hole(i)));
    }

    use super::*;

    /// Merging composites the back layer under the front one in 8 bits and takes its back
    /// depth, or moves into it where the front layer misses the pixel; merging to one drops the
    /// layers (the frame's color is their composite already). Segments out of depth order are
    /// refused.
    #[test]
    fn merging_layers_composites_them_and_checks_refuse_gaps() {
        let cam = Camera::orbit(1.0, 0.0, 0.0, 0.0, 1.0, 45.0, Viewport::new(2, 1));
        let mut f = Frame25D::empty(&cam, DepthPrecision::Bits8, DepthRange { near: 0.2, far: 0.8 });
        let layer = |rgba: [u8; 4], front: u8, back: u8| {
            let mut l = Layer::new(DepthPrecision::Bits8, 2);
            l.color[..4].copy_from_slice(&rgba);
            (l.front, l.back) = (DepthBuffer::U8(vec![front, 0]), DepthBuffer::U8(vec![back, 0]));
            l
        };
        f.layers =
            vec![layer([100, 50, 0, 128], 10, 20), layer([0, 100, 200, 200], 30, 40), layer([50, 0, 0, 100], 50, 60)];
        f.check_layers().unwrap();
        let mut two = f.clone();
        two.merge_layers(2);
        let t = 255 - 200u32;
        let want: Vec<u8> = [0u32, 100, 200, 200]
            .iter()
            .zip([50u32, 0, 0, 100])
            .map(|(&a, b)| (a + (t * b + 127) / 255) as u8)
            .collect();
        assert_eq!(two.layers.len(), 2);
        assert_eq!(&two.layers[1].color[..4], &want[..]);
        assert_eq!((two.layers[1].front.code(0), two.layers[1].back.code(0)), (30, 60));
        assert_eq!(two.layers[0], f.layers[0]);
        let mut one = f.clone();
        one.merge_layers(1);
        assert!(one.layers.is_empty());
        let mut gap = f.clone();
        gap.layers[1] = Layer::new(DepthPrecision::Bits8, 2);
        gap.check_layers().unwrap();
        gap.merge_layers(2);
        assert_eq!((gap.layers[1].front.code(0), &gap.layers[1].color[..4]), (50, &[50u8, 0, 0, 100][..]));
        let mut overlap = f.clone();
        overlap.layers[2].front.set_code(0, 35);
        assert!(matches!(overlap.check_layers(), Err(LayerError::Overlap { layer: 2, .. })));
        let mut colored_hole = f.clone();
        colored_hole.layers[2].color[4] = 9;
        assert!(matches!(colored_hole.check_layers(), Err(LayerError::ColorInHole { layer: 2, pixel: 1 })));
    }

    #[test]
    fn quantization_round_trips_codes_and_reserves_zero() {
        for p in [DepthPrecision::Bits8, DepthPrecision::Bits16] {
            for q in 1..=p.max_code().min(4096) as u16 {
                let d = p.dequantize(q).unwrap();
                assert_eq!(p.quantize(d), q);
            }
            assert_eq!(p.dequantize(0), None);
            assert_eq!(p.quantize(0.0), 1);
            assert_eq!(p.quantize(1.0) as u32, p.max_code());
        }
    }

    #[test]
    fn heuristic_names_parse_back() {
        for h in DepthHeuristic::ALL {
            assert_eq!(h.name().parse::<DepthHeuristic>().unwrap(), h);
        }
        assert!("nearest".parse::<DepthHeuristic>().is_err());
    }

    #[test]
    fn depth_range_of_box_in_front_and_straddling() {
        let cam = Camera::orbit(3f64.sqrt() * 0.5, 0.0, 0.0, 0.0, 1.0, 45.0, Viewport::new(8, 8));
        let r = DepthRange::of_box(&cam.view_proj(), DVec3::splat(-0.5), DVec3::splat(0.5)).unwrap();
        assert!(0.0 < r.near && r.near < r.far && r.far < 1.0, "{r:?}");
        let proj = crate::camera::perspective(1.0, 1.0, 0.01, 10.0);
        let inside = Camera { view: DMat4::IDENTITY, proj, ..cam };
        let r = DepthRange::of_box(&inside.view_proj(), DVec3::splat(-0.5), DVec3::splat(0.5)).unwrap();
        assert_eq!(r.near, 0.0);
    }
}
