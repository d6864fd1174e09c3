//! Compression of 2.5D frames: snap for color (thesis 6.5.1) and, for depth, snap or voxwarp's
//! depth codec.
//!
//! **The depth codec** (thesis 6.3.3 leaves depth compression as future work): depth of a volume
//! is piecewise smooth, so each code is replaced by its residual against the LOCO-I median edge
//! detector (MED) prediction from the left, upper and upper-left neighbours — near zero on
//! smooth surfaces and in holes, large only at silhouettes. For 8-bit depth the residuals are
//! then written as 2-bit symbols (0, +1, −1, escape) with escaped bytes in a second stream, and
//! both streams go through snap, which collapses the runs of zero symbols. 16-bit residuals go
//! through snap as they are. Lossless, one pass each way. MED reads only source codes, so the
//! 8-bit encoder computes a row in vector lanes; the decoder needs each decoded neighbour and
//! runs a pixel at a time.
//!
//! Decoders check the decompressed size against the frame's dimensions before allocating.

use crate::wire::{ColorCodec, DepthCodec};
use reprojection::{DepthBuffer, DepthPrecision};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CodecError {
    #[error("compressed data would expand to {got} bytes, expected {expected}")]
    WrongSize { expected: usize, got: usize },
    #[error("corrupt snappy data: {0}")]
    Snappy(String),
    #[error("corrupt JPEG: {0}")]
    Jpeg(String),
}

fn snap_encode(bytes: &[u8]) -> Vec<u8> {
    snap::raw::Encoder::new().compress_vec(bytes).expect("snap compresses any input below 4 GiB")
}

fn snap_decode(data: &[u8], expected: usize) -> Result<Vec<u8>, CodecError> {
    let got = snap::raw::decompress_len(data).map_err(|e| CodecError::Snappy(e.to_string()))?;
    if got != expected {
        return Err(CodecError::WrongSize { expected, got });
    }
    snap::raw::Decoder::new().decompress_vec(data).map_err(|e| CodecError::Snappy(e.to_string()))
}

/// `rgba` is `width` × `height` premultiplied RGBA8.
pub fn encode_color(rgba: &[u8], width: u32, height: u32, codec: ColorCodec) -> Vec<u8> {
    match codec {
        ColorCodec::Raw => rgba.to_vec(),
        ColorCodec::Snappy => snap_encode(rgba),
        ColorCodec::Jpeg(q) => encode_jpeg(rgba, width, height, q),
    }
}

pub fn decode_color(data: &[u8], width: u32, height: u32, codec: ColorCodec) -> Result<Vec<u8>, CodecError> {
    let expected = width as usize * height as usize * 4;
    match codec {
        ColorCodec::Raw if data.len() == expected => Ok(data.to_vec()),
        ColorCodec::Raw => Err(CodecError::WrongSize { expected, got: data.len() }),
        ColorCodec::Snappy => snap_decode(data, expected),
        ColorCodec::Jpeg(_) => decode_jpeg(data, width, height),
    }
}

/// JPEG blob: u32 LE length of the JPEG stream, the stream (the premultiplied RGB; JPEG has no
/// alpha), then the alpha plane through snap, lossless: holes and edges keep their exact
/// coverage, which the warp's hole test reads.
fn encode_jpeg(rgba: &[u8], width: u32, height: u32, quality: u8) -> Vec<u8> {
    let mut out = vec![0u8; 4];
    if width > 0 && height > 0 {
        let enc = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
        // Dimensions up to 16384 (the wire's limit) fit JPEG's u16.
        enc.encode(rgba, width as u16, height as u16, jpeg_encoder::ColorType::Rgba)
            .expect("JPEG encodes any RGBA buffer of its size");
    }
    let len = (out.len() - 4) as u32;
    out[..4].copy_from_slice(&len.to_le_bytes());
    let alpha: Vec<u8> = rgba.chunks_exact(4).map(|p| p[3]).collect();
    out.extend(snap_encode(&alpha));
    out
}

fn decode_jpeg(data: &[u8], width: u32, height: u32) -> Result<Vec<u8>, CodecError> {
    use zune_core::bytestream::ZCursor;
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let bad = |m: String| CodecError::Jpeg(m);
    let n = width as usize * height as usize;
    let len = data
        .get(..4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        .ok_or_else(|| bad("no length".into()))?;
    let (jpeg, alpha) =
        data[4..].split_at_checked(len).ok_or_else(|| bad(format!("a stream of {len} bytes in {}", data.len() - 4)))?;
    let alpha = snap_decode(alpha, n)?;
    if n == 0 {
        return Ok(Vec::new());
    }
    // The size is checked from the header before anything is decoded: a forged header cannot
    // make the decoder allocate more than this frame.
    let opts = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_max_width(width as usize)
        .set_max_height(height as usize);
    let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(jpeg), opts);
    d.decode_headers().map_err(|e| bad(e.to_string()))?;
    let info = d.info().ok_or_else(|| bad("no header".into()))?;
    if (info.width as u32, info.height as u32) != (width, height) {
        return Err(bad(format!("{}x{} where the frame is {width}x{height}", info.width, info.height)));
    }
    let rgb = d.decode().map_err(|e| bad(e.to_string()))?;
    if rgb.len() != 3 * n {
        return Err(CodecError::WrongSize { expected: 3 * n, got: rgb.len() });
    }
    // Premultiplied: no channel may exceed the (exact) alpha, whatever JPEG's ringing did.
    Ok(rgb.chunks_exact(3).zip(&alpha).flat_map(|(c, &a)| [c[0].min(a), c[1].min(a), c[2].min(a), a]).collect())
}

/// Deferred shading's normal buffer (octahedral codes, see `reprojection::shading`): the x and
/// y halves as two planes of little-endian u16, then snap. Planes keep each half's slowly
/// varying high bytes together, which is most of what snap finds.
pub fn encode_normals(oct: &[u32]) -> Vec<u8> {
    let mut planes = Vec::with_capacity(oct.len() * 4);
    for half in [0, 16] {
        planes.extend(oct.iter().flat_map(|c| ((c >> half) as u16).to_le_bytes()));
    }
    snap_encode(&planes)
}

pub fn decode_normals(data: &[u8], width: u32, height: u32) -> Result<Vec<u32>, CodecError> {
    let n = width as usize * height as usize;
    let planes = snap_decode(data, n * 4)?;
    let (x, y) = planes.split_at(n * 2);
    Ok(x.chunks_exact(2)
        .zip(y.chunks_exact(2))
        .map(|(x, y)| u16::from_le_bytes([x[0], x[1]]) as u32 | (u16::from_le_bytes([y[0], y[1]]) as u32) << 16)
        .collect())
}

/// LOCO-I's median edge detector.
#[inline(always)]
fn med(a: i32, b: i32, c: i32) -> i32 {
    if c >= a.max(b) {
        a.min(b)
    } else if c <= a.min(b) {
        a.max(b)
    } else {
        a + b - c
    }
}

/// MED's prediction for pixel `i` from its left, upper and upper-left neighbours in `codes`
/// (already decoded ones, when unpredicting in place).
#[inline(always)]
fn med_at(codes: &[u16], i: usize, w: usize) -> i32 {
    let (col, row) = (i % w, i / w);
    let a = if col > 0 {
        codes[i - 1] as i32
    } else if row > 0 {
        codes[i - w] as i32
    } else {
        0
    };
    let b = if row > 0 { codes[i - w] as i32 } else { a };
    let c = if row > 0 && col > 0 { codes[i - w - 1] as i32 } else { b };
    med(a, b, c)
}

/// Residuals against MED, wrapping modulo 2^bits.
fn predict(codes: &[u16], w: usize, mask: u32, out: &mut Vec<u16>) {
    out.clear();
    out.extend((0..codes.len()).map(|i| ((codes[i] as i32 - med_at(codes, i, w)) as u32 & mask) as u16));
}

fn unpredict(res: &mut [u16], w: usize, mask: u32) {
    for i in 0..res.len() {
        res[i] = ((res[i] as i32 + med_at(res, i, w)) as u32 & mask) as u16;
    }
}

fn codes_of(depth: &DepthBuffer) -> Vec<u16> {
    match depth {
        DepthBuffer::U8(v) => v.iter().map(|&x| x as u16).collect(),
        DepthBuffer::U16(v) => v.clone(),
    }
}

fn to_bytes(codes: &[u16], p: DepthPrecision) -> Vec<u8> {
    match p {
        DepthPrecision::Bits8 => codes.iter().map(|&x| x as u8).collect(),
        DepthPrecision::Bits16 => codes.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}

fn from_bytes(bytes: &[u8], p: DepthPrecision) -> Vec<u16> {
    match p {
        DepthPrecision::Bits8 => bytes.iter().map(|&x| x as u16).collect(),
        DepthPrecision::Bits16 => bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect(),
    }
}

fn buffer(codes: Vec<u16>, p: DepthPrecision) -> DepthBuffer {
    match p {
        DepthPrecision::Bits8 => DepthBuffer::U8(codes.into_iter().map(|x| x as u8).collect()),
        DepthPrecision::Bits16 => DepthBuffer::U16(codes),
    }
}

fn mask(p: DepthPrecision) -> u32 {
    match p {
        DepthPrecision::Bits8 => 0xff,
        DepthPrecision::Bits16 => 0xffff,
    }
}

/// MED prediction of pixel `col` > 0 from the row above (`up`) and the current row.
#[inline(always)]
fn med8(left: u8, up: u8, upleft: u8) -> u8 {
    let (mn, mx) = (left.min(up), left.max(up));
    if upleft >= mx {
        mn
    } else if upleft <= mn {
        mx
    } else {
        left.wrapping_add(up).wrapping_sub(upleft)
    }
}

const ZERO16: [u8; 16] = [0; 16];

/// Symbol of a residual: 0 → 0, +1 → 1, −1 → 2, anything else → 3 (escaped).
const SYMBOL: [u8; 256] = {
    let mut t = [3u8; 256];
    t[0] = 0;
    t[1] = 1;
    t[255] = 2;
    t
};
const RESIDUAL: [u8; 3] = [0, 1, 255];

/// Whether the 16 pixels from `col` (a multiple of 16) are holes over holes: MED predicts 0
/// there and every residual is 0, so their symbols stay 0.
#[inline(always)]
fn hole_run(cur: &[u8], up: Option<&[u8]>, col: usize, w: usize) -> bool {
    col + 16 <= w && (col == 0 || cur[col - 1] == 0) && up.is_none_or(|u| u[col..col + 16] == ZERO16)
}

/// 8-bit depth: [u32 symbol-stream length][snap(2-bit symbols)][snap(escaped residuals)].
/// Symbols are row-major, each row padded to whole bytes. Every prediction reads the source
/// codes, so a row's residuals are independent: they are computed a row at a time in wide
/// lanes (i16, so MED's clamp form needs no branch), packed four to a byte, and only bytes
/// holding an escape are looked at one symbol at a time. The stream is
/// [`encode_depth8_reference`]'s, byte for byte.
fn encode_depth8(codes: &[u8], w: usize) -> Vec<u8> {
    let row_bytes = w.div_ceil(4);
    let h = codes.len() / w;
    let mut sym = vec![0u8; row_bytes * h];
    let mut esc = Vec::new();
    let (mut res, mut syms) = (vec![0u8; row_bytes * 4], vec![0u8; row_bytes * 4]);
    for row in 0..h {
        let src = &codes[row * w..(row + 1) * w];
        let up = &codes[row.saturating_sub(1) * w..row.max(1) * w];
        if all_zero(src) && all_zero(up) {
            continue; // holes under holes: every residual and symbol is 0
        }
        match row {
            0 => left_residuals(src, &mut res[..w]),
            _ => med_residuals(src, up, &mut res[..w]),
        }
        let out = &mut sym[row * row_bytes..(row + 1) * row_bytes];
        pack_symbols(&res, &mut syms, out);
        push_escapes(&res, out, &mut esc);
    }
    depth8_stream(&sym, &esc)
}

/// Whether every code is 0, OR-ed in blocks (a loop that stops early does not vectorize).
fn all_zero(codes: &[u8]) -> bool {
    codes.chunks(64).all(|c| c.iter().fold(0, |acc, &x| acc | x) == 0)
}

/// The 8-bit stream: the snapped symbol stream's length, it, then the snapped escapes.
fn depth8_stream(sym: &[u8], esc: &[u8]) -> Vec<u8> {
    let (s, e) = (snap_encode(sym), snap_encode(esc));
    let mut out = Vec::with_capacity(4 + s.len() + e.len());
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(&s);
    out.extend_from_slice(&e);
    out
}

/// The first row's residuals: against the left neighbour (0 before the first).
fn left_residuals(src: &[u8], res: &mut [u8]) {
    res[0] = src[0];
    for ((r, &x), &left) in res[1..].iter_mut().zip(&src[1..]).zip(src) {
        *r = x.wrapping_sub(left);
    }
}

/// A later row's residuals against MED, written as clamp(a + b − c, min(a, b), max(a, b)),
/// which is [`med8`] without branches: past max(a, b), c ≥ max means a + b − c ≤ min, and so
/// on. The first column is predicted from the code above it.
fn med_residuals(src: &[u8], up: &[u8], res: &mut [u8]) {
    res[0] = src[0].wrapping_sub(up[0]);
    let lanes = res[1..].iter_mut().zip(&src[1..]).zip(src).zip(&up[1..]).zip(up);
    for ((((r, &x), &a), &b), &c) in lanes {
        let (a, b, c) = (a as i16, b as i16, c as i16);
        let pred = a.wrapping_add(b).wrapping_sub(c).clamp(a.min(b), a.max(b));
        *r = x.wrapping_sub(pred as u8);
    }
}

/// Four residuals' symbols to a byte, the first in the low bits (padding residuals are 0).
/// Symbols are found a byte per lane, then each u32 of four is folded into its low byte by
/// two shifts (s1 from bit 8 to 2, then s2 and s3 from 16 and 18 to 4 and 6), so both loops
/// run in vector lanes.
fn pack_symbols(res: &[u8], syms: &mut [u8], out: &mut [u8]) {
    for (s, &r) in syms.iter_mut().zip(res) {
        *s = if r == 0 {
            0
        } else if r == 1 {
            1
        } else if r == 255 {
            2
        } else {
            3
        };
    }
    for (o, s) in out.iter_mut().zip(syms.chunks_exact(4)) {
        let v = u32::from_le_bytes([s[0], s[1], s[2], s[3]]);
        let t = v | v >> 6;
        *o = (t | t >> 12) as u8;
    }
}

/// Appends the residuals whose symbol is an escape, in order. Eight symbol bytes are tested
/// at once: a pair of bits is 0b11 where `x & x >> 1` has its low bit set.
fn push_escapes(res: &[u8], syms: &[u8], esc: &mut Vec<u8>) {
    const LOW: u64 = 0x5555_5555_5555_5555;
    for (k, chunk) in syms.chunks(8).enumerate() {
        let mut word = [0u8; 8];
        word[..chunk.len()].copy_from_slice(chunk);
        let x = u64::from_le_bytes(word);
        let mut escapes = x & (x >> 1) & LOW;
        while escapes != 0 {
            let pair = escapes.trailing_zeros() as usize / 2;
            esc.push(res[k * 32 + pair]);
            escapes &= escapes - 1;
        }
    }
}

/// [`encode_depth8`] one pixel at a time, as first written: the reference its lanes are
/// tested against, and `bench codec`'s `med+snappy-scalar` row.
pub fn encode_depth8_reference(codes: &[u8], w: usize) -> Vec<u8> {
    let row_bytes = w.div_ceil(4);
    let h = codes.len() / w;
    let mut sym = vec![0u8; row_bytes * h];
    let mut esc = Vec::new();
    for row in 0..h {
        let src = &codes[row * w..(row + 1) * w];
        let up = (row > 0).then(|| &codes[(row - 1) * w..row * w]);
        let out = &mut sym[row * row_bytes..(row + 1) * row_bytes];
        let mut put = |col: usize, r: u8| {
            let code = SYMBOL[r as usize];
            if code == 3 {
                esc.push(r);
            }
            out[col / 4] |= code << ((col % 4) * 2);
        };
        put(0, src[0].wrapping_sub(up.map_or(0, |u| u[0])));
        let mut col = 1;
        while col < w {
            if col % 16 == 0 && src[col..(col + 16).min(w)] == ZERO16[..(16).min(w - col)] && hole_run(src, up, col, w)
            {
                col += 16;
                continue;
            }
            let pred = match up {
                None => src[col - 1],
                Some(u) => med8(src[col - 1], u[col], u[col - 1]),
            };
            put(col, src[col].wrapping_sub(pred));
            col += 1;
        }
    }
    depth8_stream(&sym, &esc)
}

fn decode_depth8(data: &[u8], n: usize, w: usize) -> Result<Vec<u8>, CodecError> {
    let bad = |m: &str| CodecError::Snappy(m.to_string());
    let h = n / w;
    let row_bytes = w.div_ceil(4);
    let head: [u8; 4] = data.get(..4).and_then(|h| h.try_into().ok()).ok_or_else(|| bad("no stream header"))?;
    let slen = u32::from_le_bytes(head) as usize;
    let s = data.get(4..4 + slen).ok_or_else(|| bad("symbol stream cut short"))?;
    let sym = snap_decode(s, row_bytes * h)?;
    let e = &data[4 + slen..];
    let elen = snap::raw::decompress_len(e).map_err(|x| bad(&x.to_string()))?;
    if elen > n {
        return Err(CodecError::WrongSize { expected: n, got: elen });
    }
    let esc = snap_decode(e, elen)?;
    let mut esc = esc.iter();
    let mut codes = vec![0u8; n];
    for row in 0..h {
        let (done, rest) = codes.split_at_mut(row * w);
        let up = (row > 0).then(|| &done[(row - 1) * w..]);
        let cur = &mut rest[..w];
        let syms = &sym[row * row_bytes..(row + 1) * row_bytes];
        let mut residual = |col: usize| -> Result<u8, CodecError> {
            match (syms[col / 4] >> ((col % 4) * 2)) & 3 {
                3 => esc.next().copied().ok_or_else(|| bad("escape stream cut short")),
                c => Ok(RESIDUAL[c as usize]),
            }
        };
        cur[0] = residual(0)?.wrapping_add(up.map_or(0, |u| u[0]));
        let mut col = 1;
        while col < w {
            if col % 16 == 0
                && syms[col / 4..(col / 4 + 4).min(row_bytes)].iter().all(|&b| b == 0)
                && hole_run(cur, up, col, w)
            {
                col += 16; // zero residuals over zero neighbours: the codes stay 0
                continue;
            }
            let pred = match up {
                None => cur[col - 1],
                Some(u) => med8(cur[col - 1], u[col], u[col - 1]),
            };
            cur[col] = residual(col)?.wrapping_add(pred);
            col += 1;
        }
    }
    Ok(codes)
}

pub fn encode_depth(depth: &DepthBuffer, width: u32, codec: DepthCodec) -> Vec<u8> {
    let p = depth.precision();
    if let (DepthCodec::PredictSnappy, DepthBuffer::U8(codes)) = (codec, depth) {
        return encode_depth8(codes, width.max(1) as usize);
    }
    match codec {
        DepthCodec::Raw => to_bytes(&codes_of(depth), p),
        DepthCodec::Snappy => snap_encode(&to_bytes(&codes_of(depth), p)),
        DepthCodec::PredictSnappy => {
            let mut res = Vec::new();
            predict(&codes_of(depth), width.max(1) as usize, mask(p), &mut res);
            snap_encode(&to_bytes(&res, p))
        }
    }
}

pub fn decode_depth(
    data: &[u8],
    width: u32,
    height: u32,
    p: DepthPrecision,
    codec: DepthCodec,
) -> Result<DepthBuffer, CodecError> {
    let n = width as usize * height as usize;
    if codec == DepthCodec::PredictSnappy && p == DepthPrecision::Bits8 {
        return Ok(DepthBuffer::U8(decode_depth8(data, n, width.max(1) as usize)?));
    }
    let expected = n * if p == DepthPrecision::Bits8 { 1 } else { 2 };
    let bytes = match codec {
        DepthCodec::Raw if data.len() == expected => data.to_vec(),
        DepthCodec::Raw => return Err(CodecError::WrongSize { expected, got: data.len() }),
        DepthCodec::Snappy | DepthCodec::PredictSnappy => snap_decode(data, expected)?,
    };
    let mut codes = from_bytes(&bytes, p);
    if codec == DepthCodec::PredictSnappy {
        unpredict(&mut codes, width.max(1) as usize, mask(p));
    }
    Ok(buffer(codes, p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn depth_codecs_round_trip_exactly(w in 1u32..40, h in 1u32..30, seed in any::<u64>(), wide in any::<bool>(), smooth in any::<bool>()) {
            let n = (w * h) as usize;
            let p = if wide { DepthPrecision::Bits16 } else { DepthPrecision::Bits8 };
            let max = p.max_code() as u64;
            let codes: Vec<u16> = (0..n as u64)
                .map(|i| if smooth { ((i % w as u64) * 3 + i / w as u64) % (max + 1) } else { seed.wrapping_mul(i * 2 + 1).rotate_left(17) % (max + 1) } as u16)
                .collect();
            let depth = buffer(codes, p);
            for codec in [DepthCodec::Raw, DepthCodec::Snappy, DepthCodec::PredictSnappy] {
                let enc = encode_depth(&depth, w, codec);
                prop_assert_eq!(&decode_depth(&enc, w, h, p, codec).unwrap(), &depth);
            }
        }

        /// The lane encoder against the one-pixel-at-a-time one, byte for byte, on depth with
        /// holes, runs, smooth ramps, silhouettes and noise, at widths around the 4-symbol
        /// byte and the 8-byte escape word.
        #[test]
        fn the_lane_depth_encoder_writes_the_reference_stream(w in 1usize..80, h in 1usize..12, seed in any::<u64>(), kind in 0u8..4) {
            let codes: Vec<u8> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as u64, (i / w) as u64);
                    let noise = seed.wrapping_mul(i as u64 * 2 + 1).rotate_left(23);
                    match kind {
                        0 => (noise % 256) as u8,
                        1 => if (x + y * 3 + seed % 7) % 11 < 4 { 0 } else { (100 + x + y) as u8 },
                        2 => (x * 2 + y + noise % 3) as u8,
                        _ => [0u8, 1, 2, 255, 254, 128][(noise % 6) as usize],
                    }
                })
                .collect();
            prop_assert_eq!(encode_depth8(&codes, w), encode_depth8_reference(&codes, w));
        }

        #[test]
        fn normal_codec_round_trips_exactly(oct in proptest::collection::vec(any::<u32>(), 1..300)) {
            let n = oct.len() as u32;
            prop_assert_eq!(decode_normals(&encode_normals(&oct), n, 1).unwrap(), oct.clone());
            prop_assert!(decode_normals(&encode_normals(&oct), n + 1, 1).is_err());
        }

        #[test]
        fn color_codecs_round_trip_exactly(data in proptest::collection::vec(any::<u8>(), 0..400)) {
            let n = data.len() / 4 * 4;
            let rgba = &data[..n];
            for codec in [ColorCodec::Raw, ColorCodec::Snappy] {
                let enc = encode_color(rgba, (n / 4) as u32, 1, codec);
                prop_assert_eq!(decode_color(&enc, (n / 4) as u32, 1, codec).unwrap(), rgba.to_vec());
            }
        }
    }

    #[test]
    fn wrong_sizes_and_garbage_are_errors_not_panics() {
        let enc = encode_color(&[1, 2, 3, 4, 5, 6, 7, 8], 2, 1, ColorCodec::Snappy);
        assert_eq!(decode_color(&enc, 4, 4, ColorCodec::Snappy), Err(CodecError::WrongSize { expected: 64, got: 8 }));
        assert!(decode_depth(&[0xff, 0xff, 0xff, 0xff, 0x0f, 1, 2], 8, 8, DepthPrecision::Bits8, DepthCodec::Snappy)
            .is_err());
        assert!(decode_depth(&[1, 2, 3], 2, 2, DepthPrecision::Bits8, DepthCodec::Raw).is_err());
    }
}
