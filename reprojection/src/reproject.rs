//! CPU reprojectors: forward-warp a 2.5D frame into a target eye.
//!
//! Visibility is resolved without locks: each target pixel is one `AtomicU64` holding
//! `(z bits << 32) | rgba`. Window z of a visible point is in [0, 1], where IEEE-754 bit
//! patterns order like the values, so `fetch_min` is the z-test and the color write in one step.

use crate::camera::Camera;
use crate::frame::Frame25D;
use crate::warp::{WarpChain, WarpMatrix};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};

const EMPTY: u64 = u64::MAX;

/// How source pixels become target pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Method {
    /// The thesis method: one point per pixel, z-buffered, point size 1.
    Points,
    /// A grid mesh over the frame: each 2×2 block of pixels with depth becomes two triangles,
    /// dropped where depth jumps (a discontinuity), rasterized with interpolated color and z.
    /// Points are drawn too, so pixels at discontinuities survive.
    Mesh,
}

impl Method {
    pub const ALL: [Method; 2] = [Method::Points, Method::Mesh];

    pub fn name(self) -> &'static str {
        match self {
            Method::Points => "points",
            Method::Mesh => "mesh",
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, thiserror::Error)]
#[error("unknown reprojection method '{0}' (expected points or mesh)")]
pub struct UnknownMethod(pub String);

impl FromStr for Method {
    type Err = UnknownMethod;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| UnknownMethod(s.to_string()))
    }
}

/// A reprojected image: color, target window z and the hole mask, row 0 on top.
#[derive(Clone, Debug, Default)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    /// Premultiplied RGBA8; holes hold the background color.
    pub color: Vec<u8>,
    /// Target window z; `f32::INFINITY` at holes.
    pub depth: Vec<f32>,
    /// `true` where no source point landed.
    pub hole: Vec<bool>,
}

impl Image {
    pub fn hole_count(&self) -> usize {
        self.hole.iter().filter(|&&h| h).count()
    }
}

/// A CPU reprojector that keeps its buffers between frames: no allocation in steady state.
pub struct Reprojector {
    /// Background color written into holes (premultiplied RGBA8).
    pub background: [u8; 4],
    /// Largest normalized source-depth difference a mesh triangle may span (of the depth range).
    pub discontinuity: f32,
    zbuf: Vec<AtomicU64>,
    out: Image,
}

impl Default for Reprojector {
    fn default() -> Self {
        Self::new()
    }
}

impl Reprojector {
    pub fn new() -> Self {
        Self {
            background: [0; 4],
            discontinuity: 0.04,
            zbuf: Vec::new(),
            out: Image::default(),
        }
    }

    /// Warps `frame` into `target` and returns the image, valid until the next call.
    pub fn reproject(&mut self, frame: &Frame25D, target: &Camera, method: Method) -> &Image {
        let (tw, th) = (target.viewport.width(), target.viewport.height());
        let n = tw as usize * th as usize;
        if self.zbuf.len() != n {
            self.zbuf = (0..n).map(|_| AtomicU64::new(EMPTY)).collect();
            self.out = Image {
                width: tw,
                height: th,
                color: vec![0; n * 4],
                depth: vec![0.0; n],
                hole: vec![false; n],
            };
        }
        self.zbuf
            .par_iter()
            .for_each(|z| z.store(EMPTY, Ordering::Relaxed));

        let target_cam = Target::new(target);
        let m = WarpChain::new(frame, target).window_matrix();
        let ctx = Ctx {
            frame,
            m,
            target: target_cam,
            zbuf: &self.zbuf,
            disc: self.discontinuity,
        };
        let h = frame.height as usize;
        (0..h).into_par_iter().for_each(|row| {
            ctx.points_row(row);
            if method == Method::Mesh && row + 1 < h {
                ctx.mesh_row(row);
            }
        });
        self.resolve();
        &self.out
    }

    fn resolve(&mut self) {
        let bg = self.background;
        let Image {
            color, depth, hole, ..
        } = &mut self.out;
        (
            self.zbuf.par_iter(),
            color.par_chunks_mut(4),
            depth.par_iter_mut(),
            hole.par_iter_mut(),
        )
            .into_par_iter()
            .for_each(|(z, c, d, h)| {
                let v = z.load(Ordering::Relaxed);
                if v == EMPTY {
                    c.copy_from_slice(&bg);
                    *d = f32::INFINITY;
                    *h = true;
                } else {
                    c.copy_from_slice(&(v as u32).to_le_bytes());
                    *d = f32::from_bits((v >> 32) as u32);
                    *h = false;
                }
            });
    }
}

/// Target viewport bounds, in window coordinates.
#[derive(Clone, Copy)]
struct Target {
    l: f32,
    b: f32,
    w: u32,
    h: u32,
}

impl Target {
    fn new(cam: &Camera) -> Self {
        let vp = cam.viewport;
        Self {
            l: vp.l as f32,
            b: vp.b as f32,
            w: vp.width(),
            h: vp.height(),
        }
    }

    /// Buffer index of the pixel that contains window (x, y).
    #[inline(always)]
    fn index(&self, x: f32, y: f32) -> Option<usize> {
        let cx = (x - self.l).floor();
        let ry = (self.b + self.h as f32 - y).floor();
        if cx >= 0.0 && ry >= 0.0 && cx < self.w as f32 && ry < self.h as f32 {
            Some(ry as usize * self.w as usize + cx as usize)
        } else {
            None
        }
    }
}

struct Ctx<'a> {
    frame: &'a Frame25D,
    m: WarpMatrix,
    target: Target,
    zbuf: &'a [AtomicU64],
    disc: f32,
}

/// A warped source pixel: target window position, z, and color.
#[derive(Clone, Copy)]
struct Vert {
    x: f32,
    y: f32,
    z: f32,
    d: f32,
    rgba: [f32; 4],
}

impl Ctx<'_> {
    #[inline(always)]
    fn depth(&self, i: usize) -> Option<f32> {
        let q = self.frame.depth.code(i);
        (q != 0).then(|| (q as f32 - 1.0) / self.frame.depth.precision().steps() as f32)
    }

    #[inline(always)]
    fn window(&self, col: usize, row: usize) -> (f32, f32) {
        let vp = &self.frame.viewport;
        (
            vp.l as f32 + col as f32 + 0.5,
            (vp.b + vp.h) as f32 - row as f32 - 0.5,
        )
    }

    #[inline(always)]
    fn plot(&self, idx: usize, z: f32, rgba: u32) {
        if (0.0..=1.0).contains(&z) {
            let key = ((z.to_bits() as u64) << 32) | rgba as u64;
            self.zbuf[idx].fetch_min(key, Ordering::Relaxed);
        }
    }

    fn points_row(&self, row: usize) {
        let w = self.frame.width as usize;
        for col in 0..w {
            let i = row * w + col;
            let Some(d) = self.depth(i) else { continue };
            let (xw, yw) = self.window(col, row);
            let Some([x, y, z]) = self.m.apply(xw, yw, d) else {
                continue;
            };
            if let Some(idx) = self.target.index(x, y) {
                let c = &self.frame.color[i * 4..i * 4 + 4];
                self.plot(idx, z, u32::from_le_bytes([c[0], c[1], c[2], c[3]]));
            }
        }
    }

    fn vert(&self, col: usize, row: usize) -> Option<Vert> {
        let i = row * self.frame.width as usize + col;
        let d = self.depth(i)?;
        let (xw, yw) = self.window(col, row);
        let [x, y, z] = self.m.apply(xw, yw, d)?;
        let c = &self.frame.color[i * 4..i * 4 + 4];
        Some(Vert {
            x,
            y,
            z,
            d,
            rgba: [c[0] as f32, c[1] as f32, c[2] as f32, c[3] as f32],
        })
    }

    /// Triangles between rows `row` and `row + 1`.
    fn mesh_row(&self, row: usize) {
        let w = self.frame.width as usize;
        let mut left = (self.vert(0, row), self.vert(0, row + 1));
        for col in 0..w.saturating_sub(1) {
            let right = (self.vert(col + 1, row), self.vert(col + 1, row + 1));
            let (a, c) = left; // a: top-left, c: bottom-left
            let (b, e) = right; // b: top-right, e: bottom-right
            if let (Some(a), Some(b), Some(c)) = (a, b, c) {
                self.triangle(a, b, c);
            }
            if let (Some(b), Some(c), Some(e)) = (b, c, e) {
                self.triangle(b, e, c);
            }
            left = right;
        }
    }

    fn triangle(&self, a: Vert, b: Vert, c: Vert) {
        let (dmin, dmax) = (a.d.min(b.d).min(c.d), a.d.max(b.d).max(c.d));
        if dmax - dmin > self.disc {
            return;
        }
        let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        if area.abs() < 1e-12 {
            return;
        }
        let t = &self.target;
        // Pixel centres inside the bounding box, clamped to the target.
        let x0 = ((a.x.min(b.x).min(c.x) - t.l - 0.5).ceil()).max(0.0);
        let x1 = ((a.x.max(b.x).max(c.x) - t.l - 0.5).floor()).min(t.w as f32 - 1.0);
        let top = t.b + t.h as f32;
        let r0 = ((top - a.y.max(b.y).max(c.y) - 0.5).ceil()).max(0.0);
        let r1 = ((top - a.y.min(b.y).min(c.y) - 0.5).floor()).min(t.h as f32 - 1.0);
        // A triangle of a grid mesh covers a few pixels; a huge one is a stretched edge.
        if x1 < x0 || r1 < r0 || (x1 - x0 + 1.0) * (r1 - r0 + 1.0) > 64.0 {
            return;
        }
        let inv = 1.0 / area;
        for r in r0 as u32..=r1 as u32 {
            let py = top - r as f32 - 0.5;
            for cx in x0 as u32..=x1 as u32 {
                let px = t.l + cx as f32 + 0.5;
                let wa = ((b.x - px) * (c.y - py) - (b.y - py) * (c.x - px)) * inv;
                let wb = ((c.x - px) * (a.y - py) - (c.y - py) * (a.x - px)) * inv;
                let wc = 1.0 - wa - wb;
                if wa < -1e-5 || wb < -1e-5 || wc < -1e-5 {
                    continue;
                }
                let z = wa * a.z + wb * b.z + wc * c.z;
                let mut px_rgba = [0u8; 4];
                for k in 0..4 {
                    px_rgba[k] = (wa * a.rgba[k] + wb * b.rgba[k] + wc * c.rgba[k])
                        .round()
                        .clamp(0.0, 255.0) as u8;
                }
                self.plot(
                    r as usize * t.w as usize + cx as usize,
                    z,
                    u32::from_le_bytes(px_rgba),
                );
            }
        }
    }
}
