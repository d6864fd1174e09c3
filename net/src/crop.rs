//! Sending only what is visible (issue 19): a frame's color, depth and normals are empty outside
//! the rectangle the volume's projection covers, so only that rectangle goes on the wire, and
//! the client puts it back into a frame of the full size. The rectangle is found from the
//! buffers themselves (every pixel outside it is zero in all three), so the round trip is exact
//! by construction, and a frame the volume fills is sent whole, at no cost.

use reprojection::{DepthBuffer, Frame25D};

/// Pixels `x..x + w`, rows `y..y + h` (row 0 on top).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Rect {
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
}

impl Rect {
    pub fn area(&self) -> u64 {
        self.w as u64 * self.h as u64
    }

    /// Whether it lies inside a `width` × `height` frame.
    pub fn inside(&self, width: u32, height: u32) -> bool {
        self.x as u64 + self.w as u64 <= width as u64 && self.y as u64 + self.h as u64 <= height as u64
    }
}

/// Below this share of the frame's pixels, a crop is worth its header.
pub const CROP_BELOW: f64 = 0.9;

/// The smallest rectangle outside which `f` holds only zeros (an empty rectangle for an empty
/// frame).
pub fn covered(f: &Frame25D) -> Rect {
    let (w, h) = (f.width as usize, f.height as usize);
    let used = |i: usize| {
        f.depth.code(i) != 0
            || f.color[4 * i..4 * i + 4] != [0; 4]
            || f.normals.as_ref().is_some_and(|n| n.oct[i] != 0)
            || f.layers.iter().any(|l| l.front.code(i) != 0)
    };
    let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
    for y in 0..h {
        for x in 0..w {
            if used(y * w + x) {
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1));
            }
        }
    }
    if x1 == 0 {
        return Rect { x: 0, y: 0, w: 0, h: 0 };
    }
    Rect { x: x0 as u32, y: y0 as u32, w: (x1 - x0) as u32, h: (y1 - y0) as u32 }
}

/// The rectangle to send for `f`: `None` for the whole frame.
pub fn choose(f: &Frame25D) -> Option<Rect> {
    let r = covered(f);
    let full = f.width as u64 * f.height as u64;
    ((r.area() as f64) < CROP_BELOW * full as f64).then_some(r)
}

/// The buffers inside `r`: color, depth and normals, rows of `r.w`.
pub fn cut(f: &Frame25D, r: Rect) -> (Vec<u8>, DepthBuffer, Option<Vec<u32>>) {
    let (fw, rw) = (f.width as usize, r.w as usize);
    let rows = r.y as usize..(r.y + r.h) as usize;
    let span = |y: usize| y * fw + r.x as usize..y * fw + r.x as usize + rw;
    let mut color = Vec::with_capacity(rw * r.h as usize * 4);
    let mut depth = DepthBuffer::new(f.depth.precision(), rw * r.h as usize);
    let mut normals = f.normals.as_ref().map(|_| Vec::with_capacity(rw * r.h as usize));
    let mut k = 0;
    for y in rows {
        let s = span(y);
        color.extend_from_slice(&f.color[4 * s.start..4 * s.end]);
        for i in s.clone() {
            depth.set_code(k, f.depth.code(i));
            k += 1;
        }
        if let (Some(out), Some(n)) = (normals.as_mut(), f.normals.as_ref()) {
            out.extend_from_slice(&n.oct[s]);
        }
    }
    (color, depth, normals)
}

/// Puts buffers of `r`'s size back into zeroed buffers of `width` × `height`. `r` must lie
/// inside (checked by the caller, [`Rect::inside`]).
pub fn place(
    width: u32,
    height: u32,
    r: Rect,
    color: &[u8],
    depth: &DepthBuffer,
    normals: Option<&[u32]>,
) -> (Vec<u8>, DepthBuffer, Option<Vec<u32>>) {
    let (fw, rw, n) = (width as usize, r.w as usize, width as usize * height as usize);
    let mut c = vec![0u8; n * 4];
    let mut d = DepthBuffer::new(depth.precision(), n);
    let mut o = normals.map(|_| vec![0u32; n]);
    for row in 0..r.h as usize {
        let at = (r.y as usize + row) * fw + r.x as usize;
        c[4 * at..4 * (at + rw)].copy_from_slice(&color[4 * row * rw..4 * (row + 1) * rw]);
        for k in 0..rw {
            d.set_code(at + k, depth.code(row * rw + k));
        }
        if let (Some(o), Some(src)) = (o.as_mut(), normals) {
            o[at..at + rw].copy_from_slice(&src[row * rw..(row + 1) * rw]);
        }
    }
    (c, d, o)
}

/// One layer's buffers inside `r` (color, front, back), rows of `r.w`.
pub fn cut_layer(l: &reprojection::Layer, width: u32, r: Rect) -> (Vec<u8>, DepthBuffer, DepthBuffer) {
    let (fw, rw) = (width as usize, r.w as usize);
    let mut color = Vec::with_capacity(rw * r.h as usize * 4);
    let mut front = DepthBuffer::new(l.front.precision(), rw * r.h as usize);
    let mut back = DepthBuffer::new(l.back.precision(), rw * r.h as usize);
    let mut k = 0;
    for y in r.y as usize..(r.y + r.h) as usize {
        let s = y * fw + r.x as usize..y * fw + r.x as usize + rw;
        color.extend_from_slice(&l.color[4 * s.start..4 * s.end]);
        for i in s {
            front.set_code(k, l.front.code(i));
            back.set_code(k, l.back.code(i));
            k += 1;
        }
    }
    (color, front, back)
}

/// A layer sent as the rectangle `r`, put back into a `width` × `height` frame.
pub fn place_layer(width: u32, height: u32, r: Rect, l: &reprojection::Layer) -> reprojection::Layer {
    let (color, front, _) = place(width, height, r, &l.color, &l.front, None);
    let (fw, rw) = (width as usize, r.w as usize);
    let mut back = DepthBuffer::new(l.back.precision(), fw * height as usize);
    for row in 0..r.h as usize {
        let at = (r.y as usize + row) * fw + r.x as usize;
        for k in 0..rw {
            back.set_code(at + k, l.back.code(row * rw + k));
        }
    }
    reprojection::Layer { color, front, back }
}
