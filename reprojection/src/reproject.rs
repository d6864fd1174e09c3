//! CPU reprojectors: forward-warp a 2.5D frame into a target eye.
//!
//! Visibility is resolved without locks: each target pixel is one `AtomicU64` holding
//! `(z bits << 32) | rgba`. Window z of a visible point is in [0, 1], where IEEE-754 bit
//! patterns order like the values, so `fetch_min` is the z-test and the color write in one step.
//! Resolving a pixel also resets it, so a frame costs one pass over the target, not two.
//! The display's colour-only resolve may use a half-size target of 32-bit keys instead
//! ([`Reprojector::packed`], [`Packing`]): z quantized to 12 bits over the window-z span the
//! frames can reach, above RGB at 7, 7 and 6 bits.
//!
//! Source rows are processed in bands of [`BAND`] rows, one rayon task each, with per-band
//! scratch rows that live as long as the reprojector: no allocation per frame in steady state.

use crate::camera::Camera;
use crate::frame::{DepthBuffer, Frame25D, Layer};
use crate::shading::{decode_normal, Shading};
use crate::warp::{unwarp, DiscontinuityTest, FartherBy, WarpChain};
use glam::{DMat4, Vec4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};

const EMPTY: u64 = u64::MAX;
const EMPTY32: u32 = u32::MAX;
const BAND: usize = 16;
/// Target rows one resolve task writes.
const BLOCK: usize = 16;
/// A mesh quad whose target bounding box holds more pixel centres than this is a stretched
/// discontinuity the depth test missed, not surface.
const MAX_QUAD_PIXELS: i32 = 64;

/// How source pixels become target pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Method {
    /// The thesis method: one point per pixel, z-buffered, point size 1.
    Points,
    /// A grid mesh over the frame: each 2×2 block of pixels with depth is a quad (two triangles),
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
        Self::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| UnknownMethod(s.to_string()))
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

/// A warped source pixel. `z` is NaN when the pixel is a hole or lies behind the eye.
#[derive(Clone, Copy, Default)]
struct Vert {
    x: f32,
    y: f32,
    z: f32,
    /// Normalized source depth, for the discontinuity test.
    d: f32,
    rgba: u32,
}

impl Vert {
    const NONE: Vert = Vert { x: 0.0, y: 0.0, z: f32::NAN, d: 0.0, rgba: 0 };

    #[inline(always)]
    fn valid(&self) -> bool {
        !self.z.is_nan()
    }
}

/// A CPU reprojector that keeps its buffers between frames.
pub struct Reprojector {
    /// Background color written into holes (premultiplied RGBA8).
    pub background: [u8; 4],
    /// Largest relative jump in source eye distance a mesh quad may span (0.04: its farthest
    /// corner 4 % farther than its nearest), whatever depth range the frame's codes use
    /// ([`DiscontinuityTest`]).
    pub discontinuity: f32,
    /// Also keep a mesh quad whose depth jump its neighbours predict: every edge of it
    /// continues the slope on both of its sides ([`slope_continues`]). A surface seen at a
    /// grazing angle steps by more than τ per pixel, and without this opens cracks when the
    /// warp magnifies it; an occlusion edge has a flat (or differently sloped) side, so it
    /// stays cut. Off here, as the thesis's mesh (and `eval reproject`'s figures) are; the
    /// display turns it on (`--mesh-slopes`).
    pub slopes: bool,
    /// Resolve color and the hole mask only, leaving [`Image::depth`] empty (but for layered
    /// frames): all a display shows. The warp is memory-bound (16 MB of z-buffer per 1080p
    /// eye, read and reset by every resolve), and depth would add 8 MB of writes.
    pub color_only: bool,
    /// With [`Self::color_only`], resolve through 32-bit keys ([`Packing`]) where the frames'
    /// span in the target allows: half the z-buffer's memory traffic, for colour within one
    /// 7-7-6-bit step (alpha is not kept: filled pixels read as opaque) and ties between
    /// points less than 1/4094 of that span apart. Layered frames keep 64-bit keys.
    pub packed: bool,
    zbuf: Vec<AtomicU64>,
    zbuf32: Vec<AtomicU32>,
    scratch: Vec<Vec<Vert>>,
    /// A layered frame's per-layer z-buffers, drained from `zbuf` (and the fill frames' last).
    layer_keys: Vec<Vec<u64>>,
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
            slopes: false,
            color_only: false,
            packed: false,
            zbuf: Vec::new(),
            zbuf32: Vec::new(),
            scratch: Vec::new(),
            layer_keys: Vec::new(),
            out: Image::default(),
        }
    }

    /// Warps `frame` into `target` and returns the image, valid until the next call. A frame
    /// with normals carries unlit color, and is lit for `target`'s eye (deferred shading).
    pub fn reproject(&mut self, frame: &Frame25D, target: &Camera, method: Method) -> &Image {
        self.reproject_all(&[frame], target, method)
    }

    /// Warps several frames of one scene into `target` with one depth test (post-rendering 3D
    /// warping, Mark et al. 1997): each fills the others' disocclusions. `frames[0]` (the
    /// newest) wins ties: the others' points count [`FILL_FARTHER`] farther from the eye, so they
    /// show only where they are clearly nearer or where the first left a hole, and their
    /// older shading does not speckle a surface both frames cover. With the mesh, the others
    /// are drawn as triangles only: their points at silhouettes (kept by the newest so its
    /// edges survive) carry depths of their own view and, warped farther, land beside the
    /// truth's silhouette. With points, their nearly opaque points only ([`FILL_MIN_ALPHA`]).
    pub fn reproject_all(&mut self, frames: &[&Frame25D], target: &Camera, method: Method) -> &Image {
        let (tw, th) = (target.viewport.width(), target.viewport.height());
        let n = tw as usize * th as usize;
        // A layered frame's resolve writes depth either way (it sorts fragments by it).
        let layered = frames.first().is_some_and(|f| !f.layers.is_empty());
        let depth_len = if self.color_only && !layered { 0 } else { n };
        if self.out.hole.len() != n || self.out.depth.len() != depth_len {
            self.out = Image {
                width: tw,
                height: th,
                color: vec![0; n * 4],
                depth: vec![0.0; depth_len],
                hole: vec![false; n],
            };
        }
        let bg = u32::from_le_bytes(self.background);
        if let Some(newest) = frames.first().filter(|f| !f.layers.is_empty()) {
            self.reproject_layered(newest, &frames[1..], target, method);
        } else if let Some(p) = self.packing(frames, target) {
            // Each buffer is allocated on its first use: packing halves memory, not only traffic.
            sized(&mut self.zbuf32, n, || AtomicU32::new(EMPTY32));
            let zbuf = std::mem::take(&mut self.zbuf32);
            self.warp_frames(Packed(&zbuf, p), frames, target, method);
            self.zbuf32 = zbuf;
            resolve(&mut self.out, &mut self.zbuf32, bg);
        } else {
            sized(&mut self.zbuf, n, || AtomicU64::new(EMPTY));
            let zbuf = std::mem::take(&mut self.zbuf);
            self.warp_frames(Wide(&zbuf), frames, target, method);
            self.zbuf = zbuf;
            resolve(&mut self.out, &mut self.zbuf, bg);
        }
        &self.out
    }

    /// The 32-bit keys [`Self::reproject_all`] resolves `frames` through in `target`, or `None`
    /// for 64-bit keys: without [`Self::packed`] and [`Self::color_only`], for layered frames,
    /// and where [`Packing::spanning`] finds no span.
    pub fn packing(&self, frames: &[&Frame25D], target: &Camera) -> Option<Packing> {
        let layered = frames.first().is_some_and(|f| !f.layers.is_empty());
        (self.packed && self.color_only && !layered).then(|| Packing::spanning(frames, target)).flatten()
    }

    /// Warps `frames` into `keys`, the first as the newest and the rest as fill frames.
    fn warp_frames<K: Keys>(&mut self, keys: K, frames: &[&Frame25D], target: &Camera, method: Method) {
        for (k, frame) in frames.iter().enumerate() {
            self.warp_frame_into(keys, frame, target, method, k > 0, None);
        }
    }

    /// A layered frame: each layer is warped on its own (at its segments' middles, see
    /// [`crate::frame::SegmentMid`]) with its own depth test, as one translucent sheet that
    /// hides only itself, and each target pixel then composites what the layers left there
    /// front to back by target depth. So visibility is resolved per layer, and across layers by
    /// sorting; one z-test over all layers would drop every translucent segment behind another.
    /// Fill frames (one layer) fill only pixels no layer reached.
    fn reproject_layered(&mut self, frame: &Frame25D, fills: &[&Frame25D], target: &Camera, method: Method) {
        let k = frame.layers.len().min(crate::frame::MAX_LAYERS);
        let planes = k + usize::from(!fills.is_empty());
        self.layer_keys.resize_with(planes, Vec::new);
        for (l, layer) in frame.layers.iter().take(k).enumerate() {
            self.warp_frame(frame, target, method, false, Some(layer));
            drain(&mut self.zbuf, &mut self.layer_keys[l]);
        }
        if !fills.is_empty() {
            for f in fills {
                self.warp_frame(f, target, method, true, None);
            }
            drain(&mut self.zbuf, &mut self.layer_keys[k]);
        }
        let bg = u32::from_le_bytes(self.background);
        let keys = &self.layer_keys[..planes];
        let Image { color, depth, hole, .. } = &mut self.out;
        const CHUNK: usize = 4096;
        (color.par_chunks_mut(CHUNK * 4), depth.par_chunks_mut(CHUNK), hole.par_chunks_mut(CHUNK))
            .into_par_iter()
            .enumerate()
            .for_each(|(c, (color, depth, hole))| {
                for j in 0..hole.len() {
                    let i = c * CHUNK + j;
                    let mut frags = [EMPTY; crate::frame::MAX_LAYERS];
                    for (f, plane) in frags.iter_mut().zip(&keys[..k]) {
                        *f = plane[i];
                    }
                    let frags = &mut frags[..k];
                    frags.sort_unstable();
                    let (rgba, z) = if frags[0] != EMPTY {
                        (composite(frags), f32::from_bits((frags[0] >> 32) as u32))
                    } else if let Some(&f) = keys.get(k).map(|p| &p[i]).filter(|&&f| f != EMPTY) {
                        (f as u32, f32::from_bits((f >> 32) as u32))
                    } else {
                        (bg, f32::INFINITY)
                    };
                    color[j * 4..j * 4 + 4].copy_from_slice(&rgba.to_le_bytes());
                    depth[j] = z;
                    hole[j] = z == f32::INFINITY;
                }
            });
    }

    /// Warps one frame (or one of its layers) into the z-buffer; a `fill` frame as
    /// [`Self::reproject_all`] says.
    fn warp_frame(&mut self, frame: &Frame25D, target: &Camera, method: Method, fill: bool, layer: Option<&Layer>) {
        let n = target.viewport.width() as usize * target.viewport.height() as usize;
        sized(&mut self.zbuf, n, || AtomicU64::new(EMPTY));
        // The 64-bit buffer is moved out for the call, as the scratch rows borrow `self` too.
        let zbuf = std::mem::take(&mut self.zbuf);
        self.warp_frame_into(Wide(&zbuf), frame, target, method, fill, layer);
        self.zbuf = zbuf;
    }

    fn warp_frame_into<K: Keys>(
        &mut self,
        zbuf: K,
        frame: &Frame25D,
        target: &Camera,
        method: Method,
        fill: bool,
        layer: Option<&Layer>,
    ) {
        let (sw, sh) = (frame.width as usize, frame.height as usize);
        let bands = sh.div_ceil(BAND);
        if self.scratch.len() < bands || self.scratch.first().is_some_and(|s| s.len() < 2 * sw) {
            let w = self.scratch.first().map_or(0, |s| s.len() / 2).max(sw);
            self.scratch = (0..bands.max(self.scratch.len())).map(|_| vec![Vert::NONE; 2 * w]).collect();
        }
        let mut ctx = Ctx::new_into(frame, target, zbuf, self.discontinuity, fill);
        ctx.layer = layer;
        ctx.slopes = self.slopes;
        let mesh = method == Method::Mesh;
        let fused = !mesh && ctx.fuses();
        self.scratch[..bands].par_iter_mut().enumerate().for_each(|(band, rows)| {
            let (mut prev, rest) = rows.split_at_mut(sw);
            let mut cur = &mut rest[..sw];
            let r0 = band * BAND;
            // Each band draws the quads between its rows and the row above it.
            let mut has_prev = mesh && r0 > 0;
            if has_prev {
                ctx.warp_row(r0 - 1, prev);
            }
            for row in r0..(r0 + BAND).min(sh) {
                if fused {
                    ctx.plot_row(row);
                    continue;
                }
                ctx.warp_row(row, cur);
                if !(mesh && fill) {
                    ctx.plot_points(cur);
                }
                if has_prev {
                    ctx.quads(prev, cur, row);
                }
                std::mem::swap(&mut prev, &mut cur);
                has_prev = mesh;
            }
        });
    }
}

/// Copies a z-buffer into the image and resets it for the next frame; depth only where the
/// image has a depth plane (not [`Reprojector::color_only`]). One task per [`BLOCK`] target
/// rows, each pixel's key read once (4096-pixel tasks with a depth pass of their own took
/// 0.8–1.1 ms more a 1080p eye, medians of five interleaved runs).
fn resolve<S: Stored>(out: &mut Image, zbuf: &mut [S], bg: u32) {
    let n = (BLOCK * out.width as usize).max(1);
    let Image { color, depth, hole, .. } = out;
    // Through `get_mut` (no writer runs now) the loops are plain loads and stores, which
    // the compiler can put in vector lanes; atomic ones it cannot.
    let (z, c, h) = (zbuf.par_chunks_mut(n), color.par_chunks_mut(4 * n), hole.par_chunks_mut(n));
    if depth.is_empty() {
        (z, c, h).into_par_iter().for_each(|(z, color, hole)| BlockRows { color, hole, depth: &mut [] }.write(z, bg));
    } else {
        (z, c, h, depth.par_chunks_mut(n))
            .into_par_iter()
            .for_each(|(z, color, hole, depth)| BlockRows { color, hole, depth }.write(z, bg));
    }
}

/// Grows (or shrinks) a z-buffer to `n` empty keys; a no-op at the same size.
fn sized<A>(buf: &mut Vec<A>, n: usize, empty: impl Fn() -> A) {
    if buf.len() != n {
        *buf = (0..n).map(|_| empty()).collect();
    }
}

/// A z-buffer key as stored, read back by [`resolve`] when no writer runs.
trait Stored: Send {
    /// The key's colour and window z, or `None` for an empty key; and resets it.
    fn take(&mut self) -> Option<(u32, f32)>;
}

impl Stored for AtomicU64 {
    #[inline(always)]
    fn take(&mut self) -> Option<(u32, f32)> {
        let v = std::mem::replace(self.get_mut(), EMPTY);
        (v != EMPTY).then(|| (v as u32, f32::from_bits((v >> 32) as u32)))
    }
}

impl Stored for AtomicU32 {
    /// Colour only: the z code is not window z, and packed keys are resolved colour-only.
    #[inline(always)]
    fn take(&mut self) -> Option<(u32, f32)> {
        let k = std::mem::replace(self.get_mut(), EMPTY32);
        (k != EMPTY32).then(|| (Packing::rgba(k), f32::NAN))
    }
}

/// The target a warp writes its keys into; the warp is generic over it, so each kind of key
/// gets its own loops, with no branch per point.
trait Keys: Copy + Sync {
    /// The z-test of a point at (biased) window z `z` into pixel `i`, colour write included.
    fn plot(self, i: usize, z: f32, rgba: u32);
}

/// `(z bits << 32) | rgba`.
#[derive(Clone, Copy)]
struct Wide<'a>(&'a [AtomicU64]);

/// [`Packing::key`].
#[derive(Clone, Copy)]
struct Packed<'a>(&'a [AtomicU32], Packing);

impl Keys for Wide<'_> {
    #[inline(always)]
    fn plot(self, i: usize, z: f32, rgba: u32) {
        let key = ((z.to_bits() as u64) << 32) | rgba as u64;
        // Most pixels are hit once: skip the locked CAS when the point is not nearer.
        if key < self.0[i].load(Ordering::Relaxed) {
            self.0[i].fetch_min(key, Ordering::Relaxed);
        }
    }
}

impl Keys for Packed<'_> {
    #[inline(always)]
    fn plot(self, i: usize, z: f32, rgba: u32) {
        let key = self.1.key(z, rgba);
        if key < self.0[i].load(Ordering::Relaxed) {
            self.0[i].fetch_min(key, Ordering::Relaxed);
        }
    }
}

/// 32-bit z-buffer keys: z quantized to [`PACKED_Z_BITS`] over the window-z span `[lo, hi]`
/// that every point of the frames can take in the target, above RGB rounded to 7, 7 and 6
/// bits. Comparing keys compares quantized z first, as `fetch_min` on 64-bit keys compares
/// z. What that costs, against 64-bit keys:
/// - colour: each channel within half a step, 1/254 (red, green) and 1/126 (blue) of full
///   scale, and uniform rounding error over many pixels, so the image stays ≥ 49.8 dB from
///   the 64-bit one (MSE (2²·2 + 4.05²)/36 of 255²) where both pick the same point;
/// - visibility: two points less than one step, (hi − lo)/4094 in window z, apart in the
///   same pixel may resolve either way (by colour). Within one surface that picks a
///   neighbouring sample; between two surfaces, they are as close as a 12-bit depth buffer
///   can tell apart, finer than an 8-bit frame's own depth codes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Packing {
    lo: f32,
    scale: f32,
}

/// Bits of quantized z in a 32-bit key.
pub const PACKED_Z_BITS: u32 = 12;
/// The largest z code: all ones is the empty key's.
const PACKED_Z_MAX: u32 = (1 << PACKED_Z_BITS) - 2;

impl Packing {
    /// Quantizes window z over `[lo, hi]`.
    pub fn new(lo: f64, hi: f64) -> Self {
        let span = (hi - lo).max(1e-12);
        Self { lo: lo as f32, scale: (PACKED_Z_MAX as f64 / span) as f32 }
    }

    /// The span the frames' points can reach in `target` (fill frames' biased by
    /// [`FILL_FARTHER`]), or `None` when some frame's depth slab reaches behind the target
    /// eye, where window z is unbounded near the eye and 12 bits over [0, 1] would not tell
    /// surfaces apart: those targets keep 64-bit keys. Every source point lies in its frame's
    /// slab (its viewport between the depth range's ends), a convex box whose image has w > 0
    /// wherever its corners do, and window z, a ratio of linear forms, takes its extremes over
    /// it at corners.
    pub fn spanning(frames: &[&Frame25D], target: &Camera) -> Option<Self> {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (k, f) in frames.iter().enumerate() {
            let m = WarpChain::new(f, target).to_window;
            let vp = f.viewport;
            let (x0, x1, y0, y1) = (vp.l, vp.l + vp.w, vp.b, vp.b + vp.h);
            let farther = if k > 0 { FartherBy::new(target, FILL_FARTHER) } else { FartherBy::NONE };
            for c in 0..8 {
                let p = m * glam::DVec4::new(
                    if c & 1 == 0 { x0 } else { x1 },
                    if c & 2 == 0 { y0 } else { y1 },
                    if c & 4 == 0 { 0.0 } else { 1.0 },
                    1.0,
                );
                if !(p.w > 0.0) {
                    return None;
                }
                let z = farther.apply((p.z / p.w).clamp(0.0, 1.0) as f32) as f64;
                lo = lo.min(z);
                hi = hi.max(z);
            }
        }
        (lo <= hi).then(|| Self::new(lo, hi))
    }

    /// The key of a point at window z `z` (in the span) with premultiplied colour `rgba`.
    #[inline(always)]
    pub fn key(self, z: f32, rgba: u32) -> u32 {
        // A point a rounding error outside the span clamps to its end: a tie, never a reorder.
        let code = ((z - self.lo) * self.scale + 0.5).clamp(0.0, PACKED_Z_MAX as f32) as u32;
        let [r, g, b, _] = rgba.to_le_bytes();
        let q = |v: u8, max: u32| (v as u32 * max + 127) / 255;
        (code << 20) | (q(r, 127) << 13) | (q(g, 127) << 6) | q(b, 63)
    }

    /// The colour a key holds, opaque.
    #[inline(always)]
    pub fn rgba(key: u32) -> u32 {
        let e = |q: u32, max: u32| ((q * 255 + max / 2) / max) as u8;
        u32::from_le_bytes([e((key >> 13) & 127, 127), e((key >> 6) & 127, 127), e(key & 63, 63), 255])
    }
}

/// One block of target rows of the image.
struct BlockRows<'a> {
    color: &'a mut [u8],
    hole: &'a mut [bool],
    /// Empty when only color is resolved.
    depth: &'a mut [f32],
}

impl BlockRows<'_> {
    /// Writes the block's keys (each read once, in order) as color, holes and depth, and
    /// resets them.
    #[inline(always)]
    fn write<S: Stored>(&mut self, zbuf: &mut [S], bg: u32) {
        let keys = zbuf.iter_mut().map(Stored::take);
        let pixels = self.color.chunks_exact_mut(4).zip(self.hole.iter_mut());
        if self.depth.is_empty() {
            for (v, (c, h)) in keys.zip(pixels) {
                c.copy_from_slice(&v.map_or(bg, |(rgba, _)| rgba).to_le_bytes());
                *h = v.is_none();
            }
        } else {
            for ((v, (c, h)), d) in keys.zip(pixels).zip(self.depth.iter_mut()) {
                let (rgba, z) = v.unwrap_or((bg, f32::INFINITY));
                c.copy_from_slice(&rgba.to_le_bytes());
                *h = v.is_none();
                *d = z;
            }
        }
    }
}

/// Moves the z-buffer into `out` (raw keys) and resets it.
fn drain(zbuf: &mut [AtomicU64], out: &mut Vec<u64>) {
    out.resize(zbuf.len(), EMPTY);
    out.par_chunks_mut(4096).zip(zbuf.par_chunks_mut(4096)).for_each(|(o, z)| {
        for (o, z) in o.iter_mut().zip(z) {
            // No writer runs now: a plain load and store (see `resolve`).
            *o = std::mem::replace(z.get_mut(), EMPTY);
        }
    });
}

/// Premultiplied "over", front to back, of z-sorted fragments (`EMPTY` ones last), in 8 bits
/// as the layers are stored.
fn composite(frags: &[u64]) -> u32 {
    let mut acc = [0u32; 4];
    for &f in frags.iter().take_while(|&&f| f != EMPTY) {
        let c = (f as u32).to_le_bytes();
        let t = 255 - acc[3];
        for k in 0..4 {
            acc[k] = (acc[k] + (t * c[k] as u32 + 127) / 255).min(255);
        }
    }
    u32::from_le_bytes(acc.map(|v| v as u8))
}

/// How much farther from the eye a fill frame's points count in the depth test
/// ([`FartherBy`]): 10 %. The two frames' depths of one surface differ by the depth
/// heuristic's view-dependence (a relative threshold lies inside the surface, deeper at grazing
/// angles), which on a sphere reaches several percent of its depth: a smaller bias let the
/// older frame win on ~6 % of the surface and cost 10 dB (1 % of the depth range, measured). A
/// surface the newest missed that lies more than 10 % nearer still shows. Relative, so it is
/// the same over the box's depth range and over the content's (10 % of the box's range, as it
/// was, is about 10 % of the distance at brainsmall's depth in the demo's views).
pub const FILL_FARTHER: f32 = 0.1;

/// A fill frame's pixels count only when nearly opaque: a partly transparent pixel is a
/// silhouette (or a translucent composite) whose color and depth belong to its own view, and
/// warped from another view it lands beside the truth's edge.
pub const FILL_MIN_ALPHA: u8 = 250;

/// Whether the edge between neighbouring source depths `p` and `q` is one surface: within τ
/// ([`DiscontinuityTest`]), or, with `p_out` beyond `p` and `q_out` beyond `q` on the same
/// line, each end where the other side's slope extrapolates it (`2p − p_out` within τ of `q`,
/// and `2q − q_out` of `p`). Normalized depth is affine in window x, y over a plane (as the
/// inverse eye distance is), so a plane passes at any slope, up to the codes' rounding. An
/// occluder's edge does not: the far side's slope (flat, or its own) does not reach the near
/// side. Both sides are asked for that reason: a steep side alone, extrapolated, may land on
/// the other by chance.
#[inline]
pub fn slope_continues(test: &DiscontinuityTest, p_out: Option<f32>, p: f32, q: f32, q_out: Option<f32>) -> bool {
    let one = |x: f32, y: f32| test.continuous(x.min(y), x.max(y));
    one(p, q)
        || match (p_out, q_out) {
            (Some(po), Some(qo)) => one(2.0 * p - po, q) && one(2.0 * q - qo, p),
            _ => false,
        }
}

/// Floor without a libm call (baseline x86-64 has no SSE4.1 `roundss`). Far-off coordinates
/// clamp to ±2³⁰, off any target, so neither the cast nor the correction can overflow.
#[inline(always)]
fn floor_i32(v: f32) -> i32 {
    let v = v.clamp(-1.0e9, 1.0e9);
    let i = v as i32;
    i - ((i as f32) > v) as i32
}

/// Everything one frame's warp needs, shared by the band tasks.
struct Ctx<'a, K> {
    frame: &'a Frame25D,
    zbuf: K,
    /// Columns of the source → target window matrix.
    c0: Vec4,
    c1: Vec4,
    c2: Vec4,
    c3: Vec4,
    inv_steps: f32,
    src_left: f32,
    src_top: f32,
    /// Target bounds in window coordinates.
    tl: f32,
    tb: f32,
    tw: i32,
    th: i32,
    disc: DiscontinuityTest,
    /// Where a fill frame's points count in the target's depth ([`FILL_FARTHER`]).
    farther: FartherBy,
    /// Points below this alpha are skipped (fill frames: [`FILL_MIN_ALPHA`]).
    min_alpha: u32,
    /// The square, in target pixels, each point covers ([`crate::warp::point_footprint`]).
    footprint: i32,
    /// Under 1 for a finer source: the side of the square around a point whose target pixel
    /// centres it marks ([`crate::warp::point_reach`]).
    reach: f32,
    light: Option<Light<'a>>,
    /// Warp this layer of the frame (its color, at its segments' mid depths) instead of the
    /// frame's own color and depth.
    layer: Option<&'a Layer>,
    /// Where a layer's segments are placed.
    mid: crate::frame::SegmentMid,
    /// Keep quads whose jump continues their neighbours' slope ([`Reprojector::slopes`]).
    slopes: bool,
}

/// Deferred shading at the display: what lighting a source pixel for the target eye needs.
struct Light<'a> {
    normals: &'a [u32],
    shading: Shading,
    /// Columns of source (x_win, y_win, d, 1) → object space relative to the target eye
    /// (composed in f64, so far from the origin nothing cancels in f32).
    u0: Vec4,
    u1: Vec4,
    u2: Vec4,
    u3: Vec4,
}

#[cfg(test)]
impl<'a> Ctx<'a, Wide<'a>> {
    fn new(frame: &'a Frame25D, target: &Camera, zbuf: &'a [AtomicU64], disc: f32, fill: bool) -> Self {
        Self::new_into(frame, target, Wide(zbuf), disc, fill)
    }
}

impl<'a, K: Keys> Ctx<'a, K> {
    fn new_into(frame: &'a Frame25D, target: &Camera, zbuf: K, disc: f32, fill: bool) -> Self {
        let m = WarpChain::new(frame, target).window_matrix().0;
        let vp = target.viewport;
        let light = frame.normals.as_ref().filter(|n| n.oct.len() == frame.pixel_count()).map(|n| {
            let eye = target.eye_position();
            let u = (DMat4::from_translation(-eye)
                * unwarp(&frame.view, &frame.proj, &frame.viewport, &frame.depth_range))
            .as_mat4();
            Light { normals: &n.oct, shading: n.shading, u0: u.x_axis, u1: u.y_axis, u2: u.z_axis, u3: u.w_axis }
        });
        Self {
            frame,
            zbuf,
            c0: m.x_axis,
            c1: m.y_axis,
            c2: m.z_axis,
            c3: m.w_axis,
            inv_steps: 1.0 / frame.depth.precision().steps() as f32,
            src_left: frame.viewport.l as f32,
            src_top: (frame.viewport.b + frame.viewport.h) as f32,
            tl: vp.l as f32,
            tb: vp.b as f32,
            tw: vp.width() as i32,
            th: vp.height() as i32,
            disc: DiscontinuityTest::for_target(&frame.camera(), &frame.depth_range, target, disc),
            farther: if fill { FartherBy::new(target, FILL_FARTHER) } else { FartherBy::NONE },
            min_alpha: if fill { FILL_MIN_ALPHA as u32 } else { 0 },
            footprint: crate::warp::point_footprint(&frame.camera(), target) as i32,
            reach: crate::warp::point_reach(&frame.camera(), target),
            light,
            layer: None,
            mid: crate::frame::SegmentMid::of(frame),
            slopes: false,
        }
    }

    /// Warps one source row into `out`: one matrix column add per pixel along the row.
    fn warp_row(&self, row: usize, out: &mut [Vert]) {
        let w = self.frame.width as usize;
        let (y, base) = self.row_start(row);
        let cols = row * w..(row + 1) * w;
        if let Some(l) = self.layer {
            let mid = &self.mid;
            let mut p0 = base;
            for ((i, c), v) in
                cols.clone().zip(l.color[cols.start * 4..cols.end * 4].chunks_exact(4)).zip(out.iter_mut())
            {
                let f = l.front.code(i);
                *v = if f == 0 { Vert::NONE } else { self.vert(p0, mid.d(f, l.back.code(i)), c) };
                p0 += self.c0;
            }
        } else {
            let mut out = out.iter_mut();
            self.frame_row(row, base, |v| {
                if let Some(o) = out.next() {
                    *o = v;
                }
            });
        }
        if let Some(l) = &self.light {
            self.light_row(l, row, y, out);
        }
    }

    /// Whether a point warp may plot each row as it warps it ([`Self::plot_row`]): nothing
    /// else reads the warped row when the frame is lit at the server and has no layer.
    fn fuses(&self) -> bool {
        self.light.is_none() && self.layer.is_none()
    }

    /// Warps and plots one source row's points with no scratch row between (see
    /// [`Self::fuses`]).
    fn plot_row(&self, row: usize) {
        let top = self.tb + self.th as f32;
        self.frame_row(row, self.row_start(row).1, |v| self.plot_point(&v, top));
    }

    /// A source row's window y, and the target clip position of its first pixel at depth 0.
    #[inline(always)]
    fn row_start(&self, row: usize) -> (f32, Vec4) {
        let y = self.src_top - row as f32 - 0.5;
        (y, self.c3 + self.c1 * y + self.c0 * (self.src_left + 0.5))
    }

    /// A row of the frame's own color and depth codes, warped, to `each` in order.
    #[inline(always)]
    fn frame_row(&self, row: usize, base: Vec4, mut each: impl FnMut(Vert)) {
        let w = self.frame.width as usize;
        let cols = row * w..(row + 1) * w;
        let color = &self.frame.color[cols.start * 4..cols.end * 4];
        match &self.frame.depth {
            DepthBuffer::U8(d) => self.warp_codes(base, &d[cols], color, &mut each),
            DepthBuffer::U16(d) => self.warp_codes(base, &d[cols], color, &mut each),
        }
    }

    /// Lights a warped row's unlit colors for the target eye: the view direction from the
    /// eye to each source point, and its normal.
    fn light_row(&self, l: &Light, row: usize, y: f32, out: &mut [Vert]) {
        let w = self.frame.width as usize;
        let normals = &l.normals[row * w..(row + 1) * w];
        let mut p0 = l.u3 + l.u1 * y + l.u0 * (self.src_left + 0.5);
        // Points that land off the target (a guard band, a turn) need no light; those within a
        // largest quad's reach of it may still color a triangle that reaches in.
        let reach = MAX_QUAD_PIXELS as f32 + 1.0;
        let (x0, x1) = (self.tl - reach, self.tl + self.tw as f32 + reach);
        let (y0, y1) = (self.tb - reach, self.tb + self.th as f32 + reach);
        for (v, &n) in out.iter_mut().zip(normals) {
            let q = p0 + l.u2 * v.d;
            p0 += l.u0;
            if v.valid() && v.x >= x0 && v.x <= x1 && v.y >= y0 && v.y <= y1 {
                let dir = (q.truncate() / q.w).normalize_or_zero();
                v.rgba = u32::from_le_bytes(l.shading.light(v.rgba.to_le_bytes(), decode_normal(n), dir));
            }
        }
    }

    #[inline(always)]
    fn warp_codes<Q: Copy + Into<u32>>(&self, mut p0: Vec4, codes: &[Q], color: &[u8], mut each: impl FnMut(Vert)) {
        for (q, c) in codes.iter().zip(color.chunks_exact(4)) {
            let q: u32 = (*q).into();
            each(if q == 0 { Vert::NONE } else { self.vert(p0, (q as f32 - 1.0) * self.inv_steps, c) });
            p0 += self.c0;
        }
    }

    /// The source point at normalized depth `d` on the ray whose target clip position at d = 0
    /// is `p0`.
    #[inline(always)]
    fn vert(&self, p0: Vec4, d: f32, c: &[u8]) -> Vert {
        let p = p0 + self.c2 * d;
        // Clip z in [0, w] is the view volume's depth: a point behind the near plane (or the
        // eye) is dropped here, before its window x, y can blow up, and so is every mesh
        // triangle it belongs to. The GPU reprojector applies the same rule.
        if !(p.w > 0.0 && p.z >= 0.0 && p.z <= p.w) {
            return Vert::NONE;
        }
        let inv = 1.0 / p.w;
        Vert { x: p.x * inv, y: p.y * inv, z: p.z * inv, d, rgba: u32::from_le_bytes([c[0], c[1], c[2], c[3]]) }
    }

    #[inline(always)]
    fn plot(&self, col: i32, row: i32, z: f32, rgba: u32) {
        if (0.0..=1.0).contains(&z) {
            // Biased past 1 still sorts behind every unbiased point, as IEEE bits order.
            let z = self.farther.apply(z);
            self.zbuf.plot((row * self.tw + col) as usize, z, rgba);
        }
    }

    fn plot_points(&self, verts: &[Vert]) {
        let top = self.tb + self.th as f32;
        for v in verts {
            self.plot_point(v, top);
        }
    }

    /// Plots a warped point into the pixel it falls in, or a coarser source's point into the
    /// square of its footprint centred on it; `top`: the target's top edge.
    #[inline(always)]
    fn plot_point(&self, v: &Vert, top: f32) {
        if v.valid() && v.rgba >> 24 >= self.min_alpha {
            if self.footprint > 1 {
                return self.plot_square(v, top);
            }
            let (x, y) = (v.x - self.tl, top - v.y);
            let (cx, ry) = (floor_i32(x), floor_i32(y));
            if self.reach < 1.0 {
                let h = self.reach * 0.5;
                if (x - cx as f32 - 0.5).abs() > h || (y - ry as f32 - 0.5).abs() > h {
                    return;
                }
            }
            if cx >= 0 && ry >= 0 && cx < self.tw && ry < self.th {
                self.plot(cx, ry, v.z, v.rgba);
            }
        }
    }

    /// The pixels whose centres lie within half the footprint of `v`, as the GPU's instanced
    /// points offset by whole pixels from the point (`vs_points`).
    #[cold]
    fn plot_square(&self, v: &Vert, top: f32) {
        let k = self.footprint;
        let half = (k - 1) as f32 * 0.5;
        for j in 0..k {
            for i in 0..k {
                let (cx, ry) = (floor_i32(v.x + i as f32 - half - self.tl), floor_i32(top - v.y + j as f32 - half));
                if cx >= 0 && ry >= 0 && cx < self.tw && ry < self.th {
                    self.plot(cx, ry, v.z, v.rgba);
                }
            }
        }
    }

    /// Quads between two warped rows: `a b` above `c e`, `lower` being source row `row`.
    fn quads(&self, upper: &[Vert], lower: &[Vert], row: usize) {
        for k in 0..upper.len().saturating_sub(1) {
            let (a, b, c, e) = (upper[k], upper[k + 1], lower[k], lower[k + 1]);
            match (a.valid(), b.valid(), c.valid(), e.valid()) {
                (true, true, true, true) => self.quad(a, b, c, e, k, row),
                (true, true, true, false) => self.triangle(a, b, c),
                (false, true, true, true) => self.triangle(b, e, c),
                (true, false, true, true) => self.triangle(a, e, c),
                (true, true, false, true) => self.triangle(a, b, e),
                _ => {}
            }
        }
    }

    /// Pixel-centre bounds (columns, rows) of a set of target points, or `None` when the box
    /// holds no centre (the usual case under minification) or is implausibly large.
    #[inline(always)]
    fn bounds(&self, xs: [f32; 4], ys: [f32; 4]) -> Option<(i32, i32, i32, i32)> {
        let (x0, x1) = (xs[0].min(xs[1]).min(xs[2].min(xs[3])), xs[0].max(xs[1]).max(xs[2].max(xs[3])));
        let (y0, y1) = (ys[0].min(ys[1]).min(ys[2].min(ys[3])), ys[0].max(ys[1]).max(ys[2].max(ys[3])));
        let top = self.tb + self.th as f32;
        // Centre of column cx is tl + cx + 0.5: columns with x0 ≤ centre ≤ x1.
        let c0 = (-floor_i32(-(x0 - self.tl - 0.5))).max(0);
        let c1 = floor_i32(x1 - self.tl - 0.5).min(self.tw - 1);
        let r0 = (-floor_i32(-(top - y1 - 0.5))).max(0);
        let r1 = floor_i32(top - y0 - 0.5).min(self.th - 1);
        let ok = c1 >= c0 && r1 >= r0 && (c1 - c0 + 1) * (r1 - r0 + 1) <= MAX_QUAD_PIXELS;
        ok.then_some((c0, c1, r0, r1))
    }

    fn continuous(&self, ds: &[f32]) -> bool {
        let (lo, hi) = ds.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &d| (l.min(d), h.max(d)));
        self.disc.continuous(lo, hi)
    }

    /// The normalized depth of source pixel (`col`, `row`) as the mesh reads it (the frame's,
    /// or the layer's segment middle); `None` off the frame or at a hole.
    fn source_d(&self, col: usize, row: usize) -> Option<f32> {
        let w = self.frame.width as usize;
        if col >= w || row >= self.frame.height as usize {
            return None;
        }
        let i = row * w + col;
        if let Some(l) = self.layer {
            let f = l.front.code(i);
            return (f != 0).then(|| self.mid.d(f, l.back.code(i)));
        }
        let q = self.frame.depth.code(i);
        (q != 0).then(|| (q as f32 - 1.0) * self.inv_steps)
    }

    /// Whether the quad with top-left corner (`k`, `row − 1`) and depths `a b / c e` is one
    /// sloped surface: each of its four edges within τ, or continuing the slope on both sides
    /// ([`slope_continues`]). Only asked of quads the plain test cut, so it costs little.
    #[cold]
    fn sloped(&self, k: usize, row: usize, [a, b, c, e]: [f32; 4]) -> bool {
        // `wrapping_sub`: column or row −1 is off the frame, as `source_d` sees it.
        let d = |col: usize, r: usize| self.source_d(col, r);
        let (up, l, r) = (row - 1, k.wrapping_sub(1), k + 2);
        let edge = |po, p, q, qo| slope_continues(&self.disc, po, p, q, qo);
        edge(d(l, up), a, b, d(r, up))
            && edge(d(l, row), c, e, d(r, row))
            && edge(d(k, up.wrapping_sub(1)), a, c, d(k, row + 1))
            && edge(d(k + 1, up.wrapping_sub(1)), b, e, d(k + 1, row + 1))
    }

    #[inline(always)]
    fn quad(&self, a: Vert, b: Vert, c: Vert, e: Vert, k: usize, row: usize) {
        if !self.continuous(&[a.d, b.d, c.d, e.d]) && !(self.slopes && self.sloped(k, row, [a.d, b.d, c.d, e.d])) {
            // A discontinuity through the quad may still leave one triangle on one surface.
            self.triangle(a, b, c);
            self.triangle(b, e, c);
            return;
        }
        let Some(bb) = self.bounds([a.x, b.x, c.x, e.x], [a.y, b.y, c.y, e.y]) else { return };
        let (t1, t2) = (Tri::new(a, b, c), Tri::new(b, e, c));
        self.raster(bb, |px, py| {
            t1.as_ref().and_then(|t| t.at(px, py)).or_else(|| t2.as_ref().and_then(|t| t.at(px, py)))
        });
    }

    fn triangle(&self, a: Vert, b: Vert, c: Vert) {
        if !self.continuous(&[a.d, b.d, c.d]) {
            return;
        }
        let Some(bb) = self.bounds([a.x, b.x, c.x, c.x], [a.y, b.y, c.y, c.y]) else { return };
        let Some(t) = Tri::new(a, b, c) else { return };
        self.raster(bb, |px, py| t.at(px, py));
    }

    #[inline(always)]
    fn raster(&self, (c0, c1, r0, r1): (i32, i32, i32, i32), sample: impl Fn(f32, f32) -> Option<(f32, u32)>) {
        let top = self.tb + self.th as f32;
        for r in r0..=r1 {
            let py = top - r as f32 - 0.5;
            for cx in c0..=c1 {
                if let Some((z, rgba)) = sample(self.tl + cx as f32 + 0.5, py) {
                    self.plot(cx, r, z, rgba);
                }
            }
        }
    }
}

/// A target-space triangle with barycentric set-up done once.
struct Tri {
    a: Vert,
    b: Vert,
    c: Vert,
    inv_area: f32,
}

impl Tri {
    #[inline(always)]
    fn new(a: Vert, b: Vert, c: Vert) -> Option<Self> {
        let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        (area.abs() > 1e-12).then(|| Tri { a, b, c, inv_area: 1.0 / area })
    }

    /// z and interpolated color at a pixel centre inside the triangle.
    #[inline(always)]
    fn at(&self, px: f32, py: f32) -> Option<(f32, u32)> {
        let (a, b, c) = (&self.a, &self.b, &self.c);
        let wa = ((b.x - px) * (c.y - py) - (b.y - py) * (c.x - px)) * self.inv_area;
        let wb = ((c.x - px) * (a.y - py) - (c.y - py) * (a.x - px)) * self.inv_area;
        let wc = 1.0 - wa - wb;
        const EPS: f32 = -1e-5;
        if wa < EPS || wb < EPS || wc < EPS {
            return None;
        }
        let (ca, cb, cc) = (a.rgba.to_le_bytes(), b.rgba.to_le_bytes(), c.rgba.to_le_bytes());
        let mix = |k: usize| (wa * ca[k] as f32 + wb * cb[k] as f32 + wc * cc[k] as f32 + 0.5).clamp(0.0, 255.0) as u8;
        Some((wa * a.z + wb * b.z + wc * c.z, u32::from_le_bytes([mix(0), mix(1), mix(2), mix(3)])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::DepthRange;

    /// A point a hair in front of the eye plane has a window x of any size, even infinite.
    /// Before the clamp, `floor_i32` of one below −2³¹ subtracted one from `i32::MIN`: a panic
    /// in release builds, which check overflow here.
    #[test]
    fn floor_of_far_off_coordinates_does_not_overflow() {
        for (v, want) in [
            (-1e10f32, -1_000_000_000),
            (f32::NEG_INFINITY, -1_000_000_000),
            (1e10, 1_000_000_000),
            (-2.5, -3),
            (2.5, 2),
            (-0.0, 0),
        ] {
            assert_eq!(floor_i32(v), want, "floor_i32({v})");
        }
        // The bounds of a quad with corners far off either side stay inside the target.
        let zbuf: Vec<AtomicU64> = (0..16).map(|_| AtomicU64::new(EMPTY)).collect();
        let frame = Frame25D::empty(
            &Camera::orbit(1.0, 0.0, 0.0, 0.0, 1.0, 45.0, crate::Viewport::new(4, 4)),
            crate::DepthPrecision::Bits8,
            crate::DepthRange { near: 0.1, far: 0.9 },
        );
        let ctx = Ctx::new(&frame, &frame.camera(), &zbuf, 0.04, false);
        if let Some((c0, c1, r0, r1)) = ctx.bounds([-1e12, -1e12, 3e9, f32::INFINITY], [1.0, 2.0, 1.0, 2.0]) {
            assert!(c0 >= 0 && c1 < 4 && r0 >= 0 && r1 < 4, "{c0}..{c1} × {r0}..{r1}");
        }
    }

    /// An orbit (the volume 2 radii away) and an off-axis powerwall frustum (near 2, far 6).
    fn orbit_and_wall() -> (Camera, Camera) {
        let orbit = Camera::orbit(1.0, 20.0, 10.0, 0.0, 2.0, 60.0, crate::Viewport::new(96, 64));
        let (view, proj) = crate::camera::off_axis_from_screen(
            glam::DVec3::new(-1.5, -1.0, 0.0),
            glam::DVec3::new(1.5, -1.0, 0.0),
            glam::DVec3::new(-1.5, 1.0, 0.0),
            glam::DVec3::new(0.4, 0.2, 3.0),
            2.0,
            6.0,
        );
        (orbit, Camera { view, proj, viewport: crate::Viewport::new(120, 80) })
    }

    /// Window z of a point `z` ahead of `cam`'s eye on its axis.
    fn window_z_at(cam: &Camera, z: f64) -> f64 {
        let c = cam.proj * glam::DVec4::new(0.0, 0.0, -z, 1.0);
        c.z / c.w
    }

    /// Onto a target, τ widens by how much coarser than the target's a source pixel is, in angle:
    /// 2× for a half-size frame of the same view, 4× at most; never narrower (a target coarser
    /// than the source, or a guard-banded source at the target's pitch, keeps τ).
    #[test]
    fn the_discontinuity_test_widens_with_a_coarser_source() {
        use crate::warp::DiscontinuityTest;
        let (orbit, _) = orbit_and_wall();
        let range = crate::DepthRange { near: 0.2, far: 0.8 };
        let sized = |w: u32, h: u32| Camera { viewport: crate::Viewport::new(w, h), ..orbit };
        let at = |src: &Camera, tau: f32| DiscontinuityTest::new(src, &range, tau);
        let onto = |src: &Camera, tgt: &Camera| DiscontinuityTest::for_target(src, &range, tgt, 0.16);
        let (full, half, tiny) = (sized(96, 64), sized(48, 32), sized(12, 8));
        let close = |a: DiscontinuityTest, b: DiscontinuityTest| {
            (a.k0 - b.k0).abs() <= 1e-6 * b.k0.abs() && (a.k1 - b.k1).abs() <= 1e-6
        };
        assert!(close(onto(&full, &full), at(&full, 0.16)));
        assert!(close(onto(&half, &full), at(&half, 0.32)));
        assert!(close(onto(&tiny, &full), at(&tiny, 0.64)), "8× coarser is capped at 4×");
        assert!(close(onto(&full, &half), at(&full, 0.16)), "a coarser target keeps τ");
        let banded = full.with_guard_band(5.0);
        assert!(close(onto(&banded, &full), at(&banded, 0.16)), "a guard band keeps the pitch");
        // A point's square: rate control's sizes, rounded up so the squares leave no gap.
        let footprint = |w: u32, h: u32| crate::warp::point_footprint(&sized(w, h), &full);
        assert_eq!([footprint(96, 64), footprint(72, 48), footprint(48, 32), footprint(34, 22)], [1, 2, 2, 3]);
        assert_eq!([footprint(24, 16), footprint(12, 8)], [4, 4]);
        assert_eq!(crate::warp::point_footprint(&banded, &full), 1);
        assert_eq!(crate::warp::point_footprint(&full, &half), 1, "a coarser target: one pixel");
        // A finer source's points mark only the centres within their square: ½ of a pixel
        // for a frame twice as dense, ¼ at least; 1 at the same pitch or coarser.
        let reach = |src: &Camera, tgt: &Camera| crate::warp::point_reach(src, tgt);
        assert!((reach(&full, &half) - 0.5).abs() < 1e-6, "{}", reach(&full, &half));
        assert_eq!(reach(&full, &tiny), 0.25, "8× as dense is capped at ¼");
        assert_eq!([reach(&full, &full), reach(&half, &full), reach(&banded, &full)], [1.0; 3]);
    }

    /// The discontinuity test is a relative jump in eye distance, checked in f64 against
    /// z_hi ≤ (1 + τ)·z_lo, over the box's depth range and a tighter content range, on an
    /// orbit and an off-axis (powerwall) frustum. Pairs within 1e-4 of the bound are skipped:
    /// d is f32 there. A projection without the affine inverse depth keeps the difference test.
    #[test]
    fn the_discontinuity_test_is_a_relative_jump_in_eye_distance() {
        let (orbit, wall) = orbit_and_wall();
        let mut checked = [0usize; 2];
        for (cam, (z0, z1)) in [(orbit, (3.0, 5.0)), (wall, (2.2, 5.5))] {
            for (near, far) in [(z0, z1), (z0 + 0.4, z0 + 1.0)] {
                let range = DepthRange { near: window_z_at(&cam, near), far: window_z_at(&cam, far) };
                let d = |z: f64| ((window_z_at(&cam, z) - range.near) / (range.far - range.near)) as f32;
                for tau in [0.02f32, 0.04, 0.16] {
                    let test = DiscontinuityTest::new(&cam, &range, tau);
                    assert!(test.k1 > 1.0, "the relative form under a perspective projection");
                    for i in 0..200 {
                        let lo = near + (far - near) * i as f64 / 200.0;
                        for k in 0..40 {
                            let hi = lo * (1.0 + 0.3 * k as f64 / 40.0);
                            if hi > far || (hi / lo - 1.0 - tau as f64).abs() < 1e-4 {
                                continue;
                            }
                            let want = hi <= (1.0 + tau as f64) * lo;
                            assert_eq!(test.continuous(d(lo), d(hi)), want, "τ {tau}: {lo} → {hi}");
                            checked[want as usize] += 1;
                        }
                    }
                }
            }
        }
        assert!(checked.iter().all(|&n| n > 5000), "both answers covered: {checked:?}");
        let ortho =
            Camera { proj: glam::dcamera::rh::proj::directx::orthographic(-1.0, 1.0, -1.0, 1.0, 1.0, 5.0), ..orbit };
        let test = DiscontinuityTest::new(&ortho, &DepthRange { near: 0.2, far: 0.8 }, 0.04);
        assert_eq!((test.k0, test.k1), (0.04, 1.0));
    }

    /// A fill frame's points count as if 10 % farther from the target eye: checked in f64
    /// against the window z of the point at 1.1× its distance, on an orbit and an off-axis
    /// frustum, within 2e-6 (a few f32 ulps of window z ≤ 1). Orthographic: a plain offset.
    #[test]
    fn a_fill_point_counts_farther_by_a_fraction_of_its_distance() {
        let (orbit, wall) = orbit_and_wall();
        for (cam, (z0, z1)) in [(orbit, (3.0, 5.0)), (wall, (2.2, 5.4))] {
            let farther = FartherBy::new(&cam, FILL_FARTHER);
            let mut worst = 0.0f64;
            for i in 0..=100 {
                let z = z0 + (z1 - z0) * i as f64 / 100.0;
                let got = farther.apply(window_z_at(&cam, z) as f32) as f64;
                worst = worst.max((got - window_z_at(&cam, z * (1.0 + FILL_FARTHER as f64))).abs());
            }
            assert!(worst <= 2e-6, "worst window-z error {worst:e}");
            assert_eq!(FartherBy::NONE.apply(0.37), 0.37);
        }
        let ortho =
            Camera { proj: glam::dcamera::rh::proj::directx::orthographic(-1.0, 1.0, -1.0, 1.0, 1.0, 5.0), ..orbit };
        assert_eq!(FartherBy::new(&ortho, 0.1), FartherBy { scale: 1.0, offset: 0.1 });
    }

    /// The mesh cuts the same triangles whether the codes span the box's depth range or the
    /// content's (1.7–2× tighter here, in window z), so fitting the range to the content opens no holes. The
    /// scene: a wall of vertical bands that step back and forth by `step` (under τ: folds of one
    /// surface), with a block 25 % nearer in front of it (far over τ: an occluder), seen from an
    /// eye moved sideways. The block's edge disoccludes the wall behind it in both frames. A test
    /// on the fraction of the range (`hi − lo ≤ τ`) would cut the content frame's folds as well
    /// (checked: 444 of the 13 440 inner pixels more become holes, at τ 0.04 and at 0.16).
    #[test]
    fn the_mesh_cuts_the_same_triangles_over_the_box_and_over_the_content() {
        let (w, h) = (160usize, 120usize);
        let cam = Camera::orbit(1.0, 0.0, 0.0, 0.0, 2.0, 60.0, crate::Viewport::new(w as u32, h as u32));
        // Eye distance of each pixel.
        let dist = |col: usize, row: usize, step: f64| {
            let x = (col as f64 + 0.5) / w as f64 * 2.0 - 1.0;
            let y = (row as f64 + 0.5) / h as f64 * 2.0 - 1.0;
            if x.abs() < 0.3 && y.abs() < 0.3 {
                2.9
            } else {
                3.8 * (1.0 + step * ((col / 16) % 2) as f64)
            }
        };
        let frame_over = |near: f64, far: f64, step: f64| {
            let range = DepthRange { near: window_z_at(&cam, near), far: window_z_at(&cam, far) };
            let mut f = Frame25D::empty(&cam, crate::DepthPrecision::Bits16, range);
            for i in 0..f.pixel_count() {
                let wz = window_z_at(&cam, dist(i % w, i / w, step));
                f.depth
                    .set_code(i, crate::DepthPrecision::Bits16.quantize((wz - range.near) / (range.far - range.near)));
                f.color[i * 4..i * 4 + 4].copy_from_slice(&[(i % 200) as u8, 90, 40, 255]);
            }
            f
        };
        let moved = Camera { view: glam::DMat4::from_translation(glam::DVec3::new(-0.5, 0.0, 0.0)) * cam.view, ..cam };
        for (tau, step) in [(0.04, 0.02), (0.16, 0.09)] {
            let (boxed, content) = (frame_over(2.7, 5.1, step), frame_over(2.89, 3.8 * (1.0 + step) + 0.01, step));
            let span = |f: &Frame25D| f.depth_range.far - f.depth_range.near;
            assert!(span(&boxed) > 1.6 * span(&content), "{} against {}", span(&boxed), span(&content));
            let mut rp = Reprojector::new();
            rp.discontinuity = tau;
            // Inside the border the moved eye sees past the frame's edge.
            let inner = |img: &Image| -> Vec<bool> {
                img.hole.iter().enumerate().filter(|(i, _)| (24..w - 24).contains(&(i % w))).map(|(_, &x)| x).collect()
            };
            let a = inner(rp.reproject(&boxed, &moved, Method::Mesh));
            let b = inner(rp.reproject(&content, &moved, Method::Mesh));
            let holes = a.iter().filter(|&&x| x).count();
            let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
            eprintln!("τ {tau}: {holes} holes over the box, {differ} pixels differ");
            // The disocclusion behind the block's edge (about 5 columns of its 36 rows).
            assert!(holes > 100, "τ {tau}: the block's edge opens holes ({holes})");
            assert!(differ * 1000 <= w * h, "τ {tau}: {differ} pixels differ ({holes} holes over the box)");
        }
    }

    /// 32-bit keys order by quantized z first: a point 1.5 z steps nearer wins whatever the
    /// two colours; each channel comes back within half its step (1 of 255 for red and green,
    /// 2 for blue); and no point's key is the empty one.
    #[test]
    fn packed_keys_order_by_z_and_keep_colour_within_half_a_step() {
        let (lo, hi) = (0.9f64, 0.95f64);
        let p = Packing::new(lo, hi);
        let step = (hi - lo) / PACKED_Z_MAX as f64;
        let (white, black) = (u32::MAX, 0xff00_0000u32);
        for z in [lo, 0.91, 0.93, hi - 2.0 * step] {
            for (near, far) in [(white, black), (black, white)] {
                assert!(p.key(z as f32, near) < p.key((z + 1.5 * step) as f32, far), "z {z}");
            }
        }
        for v in 0..=255u8 {
            let back = Packing::rgba(p.key(0.92, u32::from_le_bytes([v, v, v, 9]))).to_le_bytes();
            for (k, tol) in [(0, 1), (1, 1), (2, 2)] {
                assert!((back[k] as i32 - v as i32).abs() <= tol, "channel {k} of {v}: {}", back[k]);
            }
            assert_eq!(back[3], 255);
        }
        for z in [-1.0f32, 0.0, 2.0, f32::INFINITY] {
            assert_ne!(p.key(z, white), EMPTY32, "z {z}");
        }
    }

    /// Every point a warp can plot (any pixel of the viewport at any depth code, a fill
    /// frame's biased too) lies in the span `Packing::spanning` finds, for turned and
    /// off-axis targets; a target whose eye sits inside the slab gets none.
    #[test]
    fn the_packed_span_holds_every_point_the_frames_can_plot() {
        let (orbit, wall_cam) = orbit_and_wall();
        for src in [orbit, wall_cam] {
            let f = wall(&src);
            for (yaw, pitch) in [(0.0f64, 0.0f64), (12.0, -5.0), (25.0, 10.0)] {
                let turn =
                    glam::DMat4::from_rotation_x(pitch.to_radians()) * glam::DMat4::from_rotation_y(yaw.to_radians());
                let target = Camera { view: turn * src.view, ..src };
                let Some(p) = Packing::spanning(&[&f, &f], &target) else { panic!("{yaw}°, {pitch}°: no span") };
                let hi = p.lo as f64 + PACKED_Z_MAX as f64 / p.scale as f64;
                let chain = WarpChain::new(&f, &target);
                let vp = f.viewport;
                for (x, y, d) in [(0.0, 0.0, 0.0), (0.5, 0.5, 1.0), (0.3, 0.9, 0.25), (1.0, 1.0, 0.6), (1.0, 0.0, 1.0)]
                {
                    let Some([_, _, z]) = chain.apply_f64(vp.l + x * vp.w, vp.b + y * vp.h, d) else { continue };
                    if !(0.0..=1.0).contains(&z) {
                        continue;
                    }
                    let fill = FartherBy::new(&target, FILL_FARTHER).apply(z as f32) as f64;
                    for z in [z, fill] {
                        assert!(z >= p.lo as f64 - 1e-6 && z <= hi + 1e-6, "{yaw}°: z {z} outside {}..{hi}", p.lo);
                    }
                }
            }
        }
        let (orbit, _) = orbit_and_wall();
        let f = wall(&orbit);
        let d = orbit.eye_position().length(); // to the orbit's centre, inside the slab
        let inside =
            Camera { view: glam::DMat4::from_translation(glam::DVec3::new(0.0, 0.0, d)) * orbit.view, ..orbit };
        assert_eq!(Packing::spanning(&[&f], &inside), None);
    }

    /// A frame whose every pixel is surface: a wall facing the eye at normalized depth ½.
    fn wall(cam: &Camera) -> Frame25D {
        let range = crate::DepthRange { near: 0.2, far: 0.8 };
        let mut f = Frame25D::empty(cam, crate::DepthPrecision::Bits16, range);
        for i in 0..f.pixel_count() {
            f.depth.set_code(i, crate::DepthPrecision::Bits16.quantize(0.5));
            f.color[i * 4..i * 4 + 4].copy_from_slice(&[200, 100, 50, 255]);
        }
        f
    }

    /// The display's color-only resolve shows what the full one does, pixel for pixel, holes
    /// included, for both methods and a turned eye; it leaves depth out, and the reprojector
    /// switches back to a full resolve when asked.
    #[test]
    fn a_color_only_resolve_shows_the_full_resolves_color_and_holes() {
        let cam = Camera::orbit(1.0, 0.0, 0.0, 0.0, 2.0, 60.0, crate::Viewport::new(96, 64));
        let mut frame = wall(&cam);
        for (i, px) in frame.color.chunks_exact_mut(4).enumerate() {
            px.copy_from_slice(&[(i % 251) as u8, (i / 96 * 3) as u8, 7, 255]);
            if i % 13 == 0 {
                frame.depth.set_code(i, 0); // holes in the source, so the target has some
            }
        }
        let turned = Camera { view: glam::DMat4::from_rotation_y(3f64.to_radians()) * cam.view, ..cam };
        for method in Method::ALL {
            let full = Reprojector::new().reproject(&frame, &turned, method).clone();
            let mut r = Reprojector::new();
            r.color_only = true;
            let shown = r.reproject(&frame, &turned, method).clone();
            assert!(full.hole_count() > 0 && full.hole_count() < full.hole.len() / 2, "{method}: a test with holes");
            assert_eq!(shown.color, full.color, "{method}");
            assert_eq!(shown.hole, full.hole, "{method}");
            assert!(shown.depth.is_empty() && full.depth.len() == full.hole.len());
            r.color_only = false;
            assert_eq!(r.reproject(&frame, &turned, method).depth, full.depth, "{method}: full again");
        }
    }

    /// Points lit at the server take the fused row (warp and plot, no scratch row). It writes
    /// the z-buffer the scratch-row path writes, key for key: 8- and 16-bit codes, source
    /// holes, a fill frame's alpha floor and bias, and a turn that puts the frame behind the eye.
    #[test]
    fn the_fused_point_row_plots_what_the_scratch_row_does() {
        let (w, h) = (96usize, 64usize);
        let cam = Camera::orbit(1.0, 0.0, 0.0, 0.0, 2.0, 60.0, crate::Viewport::new(w as u32, h as u32));
        for precision in [crate::DepthPrecision::Bits8, crate::DepthPrecision::Bits16] {
            let mut f = Frame25D::empty(&cam, precision, crate::DepthRange { near: 0.2, far: 0.8 });
            for i in 0..f.pixel_count() {
                let code = if i % 13 == 0 { 0 } else { precision.quantize(((i * 7919) % 1000) as f64 / 1000.0) };
                f.depth.set_code(i, code);
                f.color[i * 4..i * 4 + 4].copy_from_slice(&[
                    (i % 251) as u8,
                    (i / w * 3) as u8,
                    7,
                    (200 + i % 56) as u8,
                ]);
            }
            for (yaw, pitch) in [(3.0f64, 0.0f64), (25.0, -10.0), (180.0, 0.0)] {
                let turn =
                    glam::DMat4::from_rotation_x(pitch.to_radians()) * glam::DMat4::from_rotation_y(yaw.to_radians());
                let turned = Camera { view: turn * cam.view, ..cam };
                for fill in [false, true] {
                    let keys = |fused: bool| {
                        let zbuf: Vec<AtomicU64> = (0..w * h).map(|_| AtomicU64::new(EMPTY)).collect();
                        let ctx = Ctx::new(&f, &turned, &zbuf, 0.04, fill);
                        let mut row = vec![Vert::NONE; w];
                        for r in 0..h {
                            if fused {
                                assert!(ctx.fuses());
                                ctx.plot_row(r);
                            } else {
                                ctx.warp_row(r, &mut row);
                                ctx.plot_points(&row);
                            }
                        }
                        zbuf.into_iter().map(|z| z.into_inner()).collect::<Vec<u64>>()
                    };
                    let (fused, scratch) = (keys(true), keys(false));
                    let plotted = scratch.iter().filter(|&&k| k != EMPTY).count();
                    assert_eq!(
                        plotted > if fill { 100 } else { w * h / 4 },
                        yaw < 90.0,
                        "{precision:?} yaw {yaw} fill {fill}: {plotted} plotted"
                    );
                    assert!(fused == scratch, "{precision:?} yaw {yaw} pitch {pitch} fill {fill}");
                }
            }
        }
    }

    /// A guard band of `g` degrees covers any turn of the eye of less than `g` (yaw, pitch or
    /// both), and a turn past it opens the border. Without one, any turn opens it. The mesh
    /// method, whose only holes are at borders and discontinuities (points also crack where
    /// the pixel pitch changes, which is not what a guard band is for).
    #[test]
    fn a_guard_band_of_g_degrees_leaves_no_border_holes_for_a_turn_under_g() {
        let display = Camera::orbit(1.0, 0.0, 0.0, 0.0, 2.0, 60.0, crate::Viewport::new(160, 90));
        let turned = |yaw: f64, pitch: f64| Camera {
            view: glam::DMat4::from_rotation_x(pitch.to_radians())
                * glam::DMat4::from_rotation_y(yaw.to_radians())
                * display.view,
            ..display
        };
        let mut r = Reprojector::new();
        let method = Method::Mesh;
        for g in [2.0, 5.0] {
            let frame = wall(&display.with_guard_band(g));
            assert!(frame.width > 160 && frame.height > 90);
            for (yaw, pitch) in [(g - 0.3, 0.0), (-(g - 0.3), 0.0), (0.0, -(g - 0.3)), (0.5 - g / 2.0, g / 2.0 - 0.5)] {
                let holes = r.reproject(&frame, &turned(yaw, pitch), method).hole_count();
                assert_eq!(holes, 0, "{method} g {g}: yaw {yaw} pitch {pitch}");
            }
            let past = r.reproject(&frame, &turned(g + 1.0, 0.0), method).hole_count();
            assert!(past >= 90, "{method} g {g}: a turn past the band shows {past} holes");
            let none = r.reproject(&wall(&display), &turned(g - 0.3, 0.0), method).hole_count();
            assert!(none >= 90, "{method}: without a band a {g}° turn shows {none} holes");
        }
    }

    /// The band keeps the near and far planes and the pixel pitch, widens each side by at
    /// least `g` and by less than `g` plus one pixel, and contains the display's pixel grid: a
    /// frame at an unchanged pose warps onto the display pixel for pixel (the points method,
    /// exactly; colors identical).
    #[test]
    fn a_guard_band_keeps_the_planes_the_pitch_and_the_display_grid() {
        let c = Camera::orbit(1.0, 10.0, 5.0, 0.0, 1.5, 45.0, crate::Viewport::new(640, 360));
        let ([l, r, b, t], n, f) = c.frustum();
        let g = 4f64.to_radians();
        let w = c.with_guard_band(4.0);
        let ([l2, r2, b2, t2], n2, f2) = w.frustum();
        assert!((n - n2).abs() < 1e-9 * n && (f - f2).abs() < 1e-9 * f);
        let (px, py) = ((r - l) / 640.0, (t - b) / 360.0);
        assert!(((r2 - l2) / w.viewport.w - px).abs() < 1e-12 && ((t2 - b2) / w.viewport.h - py).abs() < 1e-12);
        for (outer, inner, dir, pitch) in [(l2, l, -1.0, px), (r2, r, 1.0, px), (b2, b, -1.0, py), (t2, t, 1.0, py)] {
            let margin = dir * (outer.atan() - inner.atan());
            let one_pixel = ((inner + dir * pitch).atan() - inner.atan()).abs() * 1.5;
            assert!(margin >= g - 1e-12 && margin < g + one_pixel, "margin {}°", margin.to_degrees());
        }
        assert_eq!(c.with_guard_band(0.0), c);
        let frame = {
            let mut f = wall(&w);
            for (i, px) in f.color.chunks_exact_mut(4).enumerate() {
                px.copy_from_slice(&[(i % 251) as u8, (i / 640 % 253) as u8, (i % 7) as u8 * 30, 255]);
            }
            f
        };
        let img = Reprojector::new().reproject(&frame, &c, Method::Points).clone();
        assert_eq!(img.hole_count(), 0);
        // The display's pixel (col, row) is the frame's (col + left band, row + top band).
        let (kl, kt) = (((l - l2) / px).round() as usize, ((t2 - t) / py).round() as usize);
        let fw = w.viewport.width() as usize;
        for row in 0..360 {
            for col in 0..640 {
                let (s, d) = ((row + kt) * fw + col + kl, row * 640 + col);
                assert_eq!(&img.color[d * 4..d * 4 + 4], &frame.color[s * 4..s * 4 + 4], "pixel {col}, {row}");
            }
        }
    }
}
