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
}

impl Frame25D {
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
        }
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
        let mut depth = DepthBuffer::new(self.depth.precision(), w as usize * h as usize);
        let mut color = vec![0u8; w as usize * h as usize * 4];
        let mut normals = self.normals.as_ref().map(|n| Normals { shading: n.shading, oct: vec![0; (w * h) as usize] });
        for j in 0..h {
            let sy = (j * s + s / 2).min(self.height - 1) as usize;
            for i in 0..w {
                let sx = (i * s + s / 2).min(self.width - 1) as usize;
                let (src, dst) = (sy * self.width as usize + sx, (j * w + i) as usize);
                color[dst * 4..dst * 4 + 4].copy_from_slice(&self.color[src * 4..src * 4 + 4]);
                depth.set_code(dst, self.depth.code(src));
                if let (Some(out), Some(n)) = (normals.as_mut(), &self.normals) {
                    out.oct[dst] = n.oct[src];
                }
            }
        }
        Frame25D { width: w, height: h, color, depth, viewport: vp, normals, ..self.clone_header() }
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
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
