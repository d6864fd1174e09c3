//! Compression of 2.5D frames: snap for color (thesis 6.5.1) and, for depth, snap or voxwarp's
//! depth codec.
//!
//! **The depth codec** (thesis 6.3.3 leaves depth compression as future work): depth of a volume
//! is piecewise smooth, so each code is replaced by its residual against the LOCO-I median edge
//! detector (MED) prediction from the left, upper and upper-left neighbours — near zero on
//! smooth surfaces, large only at silhouettes — and the residuals go through snap, which turns
//! the long runs of small values into short copies. Lossless, one pass each way.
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

pub fn encode_color(rgba: &[u8], codec: ColorCodec) -> Vec<u8> {
    match codec {
        ColorCodec::Raw => rgba.to_vec(),
        ColorCodec::Snappy => snap_encode(rgba),
    }
}

pub fn decode_color(data: &[u8], width: u32, height: u32, codec: ColorCodec) -> Result<Vec<u8>, CodecError> {
    let expected = width as usize * height as usize * 4;
    match codec {
        ColorCodec::Raw if data.len() == expected => Ok(data.to_vec()),
        ColorCodec::Raw => Err(CodecError::WrongSize { expected, got: data.len() }),
        ColorCodec::Snappy => snap_decode(data, expected),
    }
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

/// Residuals against MED, wrapping modulo 2^bits.
fn predict(codes: &[u16], w: usize, mask: u32, out: &mut Vec<u16>) {
    out.clear();
    out.reserve(codes.len());
    for (i, &x) in codes.iter().enumerate() {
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
        out.push(((x as i32 - med(a, b, c)) as u32 & mask) as u16);
    }
}

fn unpredict(res: &mut [u16], w: usize, mask: u32) {
    for i in 0..res.len() {
        let (col, row) = (i % w, i / w);
        let a = if col > 0 {
            res[i - 1] as i32
        } else if row > 0 {
            res[i - w] as i32
        } else {
            0
        };
        let b = if row > 0 { res[i - w] as i32 } else { a };
        let c = if row > 0 && col > 0 { res[i - w - 1] as i32 } else { b };
        res[i] = ((res[i] as i32 + med(a, b, c)) as u32 & mask) as u16;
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

pub fn encode_depth(depth: &DepthBuffer, width: u32, codec: DepthCodec) -> Vec<u8> {
    let p = depth.precision();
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

        #[test]
        fn color_codecs_round_trip_exactly(data in proptest::collection::vec(any::<u8>(), 0..400)) {
            let n = data.len() / 4 * 4;
            let rgba = &data[..n];
            for codec in [ColorCodec::Raw, ColorCodec::Snappy] {
                let enc = encode_color(rgba, codec);
                prop_assert_eq!(decode_color(&enc, (n / 4) as u32, 1, codec).unwrap(), rgba.to_vec());
            }
        }
    }

    #[test]
    fn wrong_sizes_and_garbage_are_errors_not_panics() {
        let enc = encode_color(&[1, 2, 3, 4, 5, 6, 7, 8], ColorCodec::Snappy);
        assert_eq!(decode_color(&enc, 4, 4, ColorCodec::Snappy), Err(CodecError::WrongSize { expected: 64, got: 8 }));
        assert!(decode_depth(&[0xff, 0xff, 0xff, 0xff, 0x0f, 1, 2], 8, 8, DepthPrecision::Bits8, DepthCodec::Snappy)
            .is_err());
        assert!(decode_depth(&[1, 2, 3], 2, 2, DepthPrecision::Bits8, DepthCodec::Raw).is_err());
    }
}
