//! The thin vector-type layer (thesis 5.1.3): one trait, so the packet traversal reads like the
//! scalar code, and one implementation per instruction set.
//!
//! All `unsafe` of the CPU backend lives in this module and in [`super::tiles`]. The invariant
//! that makes the intrinsics sound is that a value of an ISA type (e.g. [`Avx512`]) exists only
//! after run-time detection found that ISA: its constructor is `detect()`, which checks
//! `is_x86_feature_detected!`. Gathers clamp their indices into the slice they read, so no
//! lane ever reads out of bounds, whatever the caller passes.

mod pair;
mod scalar;
#[cfg(target_arch = "x86_64")]
mod x86;

pub use pair::Pair;
pub use scalar::Scalar;
#[cfg(target_arch = "x86_64")]
pub use x86::{Avx2, Avx512, Sse41};

/// The most lanes a packet has (AVX-512 as a [`Pair`]): per-lane arrays are this long, and lane
/// masks fit a `u32`.
pub const MAX_LANES: usize = 32;

/// A mask with the first `lanes` bits set (`lanes` ≤ 32; `1 << 32` would overflow).
#[inline(always)]
pub fn low_bits(lanes: usize) -> u32 {
    debug_assert!(lanes <= 32);
    if lanes == 0 {
        0
    } else {
        u32::MAX >> (32 - lanes)
    }
}

/// Lane-wise f32 (`F`), i32 (`I`) and mask (`M`) vectors of one instruction set.
pub trait Simd: Copy + Send + Sync + 'static {
    const LANES: usize;
    const NAME: &'static str;
    type F: Copy;
    type I: Copy;
    type M: Copy;

    fn splat(self, v: f32) -> Self::F;
    fn splat_i(self, v: i32) -> Self::I;
    /// Loads the first `LANES` values.
    fn load(self, v: &[f32; MAX_LANES]) -> Self::F;
    fn to_array(self, v: Self::F) -> [f32; MAX_LANES];
    fn to_array_i(self, v: Self::I) -> [i32; MAX_LANES];

    fn add(self, a: Self::F, b: Self::F) -> Self::F;
    fn sub(self, a: Self::F, b: Self::F) -> Self::F;
    fn mul(self, a: Self::F, b: Self::F) -> Self::F;
    fn div(self, a: Self::F, b: Self::F) -> Self::F;
    /// a·b + c, fused where the ISA has FMA.
    fn mul_add(self, a: Self::F, b: Self::F, c: Self::F) -> Self::F;
    fn min(self, a: Self::F, b: Self::F) -> Self::F;
    fn max(self, a: Self::F, b: Self::F) -> Self::F;
    fn sqrt(self, a: Self::F) -> Self::F;
    fn floor(self, a: Self::F) -> Self::F;
    /// Truncation toward zero; NaN and out-of-range give i32::MIN.
    fn to_i(self, a: Self::F) -> Self::I;
    fn to_f(self, a: Self::I) -> Self::F;

    fn iadd(self, a: Self::I, b: Self::I) -> Self::I;
    fn isub(self, a: Self::I, b: Self::I) -> Self::I;
    fn imul(self, a: Self::I, b: Self::I) -> Self::I;
    /// Signed a > b, lane-wise.
    fn igt(self, a: Self::I, b: Self::I) -> Self::M;
    fn imin(self, a: Self::I, b: Self::I) -> Self::I;
    fn imax(self, a: Self::I, b: Self::I) -> Self::I;
    fn iand(self, a: Self::I, b: Self::I) -> Self::I;
    /// Logical right shift per lane; counts of 32 or more give 0.
    fn shr(self, a: Self::I, count: Self::I) -> Self::I;

    fn lt(self, a: Self::F, b: Self::F) -> Self::M;
    fn le(self, a: Self::F, b: Self::F) -> Self::M;
    fn gt(self, a: Self::F, b: Self::F) -> Self::M;
    fn ge(self, a: Self::F, b: Self::F) -> Self::M;
    fn eq(self, a: Self::F, b: Self::F) -> Self::M;
    fn and(self, a: Self::M, b: Self::M) -> Self::M;
    fn or(self, a: Self::M, b: Self::M) -> Self::M;
    /// a ∧ ¬b.
    fn andnot(self, a: Self::M, b: Self::M) -> Self::M;
    fn any(self, m: Self::M) -> bool;
    /// Bit k set when lane k is.
    fn bits(self, m: Self::M) -> u32;
    fn from_bits(self, bits: u32) -> Self::M;
    /// m ? a : b.
    fn select(self, m: Self::M, a: Self::F, b: Self::F) -> Self::F;
    fn select_i(self, m: Self::M, a: Self::I, b: Self::I) -> Self::I;

    /// `table[idx]` on active lanes (idx clamped into the table), 0 elsewhere.
    fn gather(self, table: &[f32], idx: Self::I, m: Self::M) -> Self::F;
    /// `table[idx]`'s four channels on active lanes (idx clamped into the table), 0 elsewhere:
    /// one row per lane, so a transfer function's RGBA is one lookup, not four gathers.
    #[inline(always)]
    fn gather4(self, table: &[[f32; 4]], idx: Self::I, m: Self::M) -> [Self::F; 4] {
        let base = self
            .imul(self.imin(self.imax(idx, self.splat_i(0)), self.splat_i(table.len() as i32 - 1)), self.splat_i(4));
        let flat = table.as_flattened();
        [
            self.gather(flat, base, m),
            self.gather(flat, self.iadd(base, self.splat_i(1)), m),
            self.gather(flat, self.iadd(base, self.splat_i(2)), m),
            self.gather(flat, self.iadd(base, self.splat_i(3)), m),
        ]
    }
    /// Four little-endian bytes at `clamp(idx, 0, len − 4)` on active lanes, 0 elsewhere.
    /// `bytes` must hold at least 4 bytes.
    fn gather_u32(self, bytes: &[u8], idx: Self::I, m: Self::M) -> Self::I;
    /// `words[idx]`'s low and high 32 bits on active lanes (idx clamped into `words`), 0
    /// elsewhere. `words` must not be empty.
    fn gather_u64(self, words: &[u64], idx: Self::I, m: Self::M) -> (Self::I, Self::I);
}

/// The instruction sets, best first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum SimdPath {
    Avx512,
    Avx2,
    Sse41,
    Scalar,
}

impl SimdPath {
    pub const ALL: [SimdPath; 4] = [SimdPath::Avx512, SimdPath::Avx2, SimdPath::Sse41, SimdPath::Scalar];

    pub fn name(self) -> &'static str {
        match self {
            SimdPath::Avx512 => "avx512",
            SimdPath::Avx2 => "avx2",
            SimdPath::Sse41 => "sse41",
            SimdPath::Scalar => "scalar",
        }
    }

    pub fn lanes(self) -> usize {
        match self {
            SimdPath::Avx512 => 32, // two vectors of 16 (simd::Pair)
            SimdPath::Avx2 => 16,   // two vectors of 8 (simd::Pair)
            SimdPath::Sse41 => 4,
            SimdPath::Scalar => 1,
        }
    }

    /// Whether this CPU runs the path.
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                SimdPath::Avx512 => Avx512::detect().is_some(),
                SimdPath::Avx2 => Avx2::detect().is_some(),
                SimdPath::Sse41 => Sse41::detect().is_some(),
                SimdPath::Scalar => true,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == SimdPath::Scalar
        }
    }

    /// The best path this CPU runs.
    pub fn best() -> Self {
        Self::ALL.into_iter().find(|p| p.supported()).unwrap_or(SimdPath::Scalar)
    }
}

impl std::str::FromStr for SimdPath {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::best()),
            _ => Self::ALL
                .into_iter()
                .find(|p| p.name() == s)
                .ok_or_else(|| format!("unknown SIMD path '{s}' (expected auto, avx512, avx2, sse41 or scalar)")),
        }
    }
}

/// Code generic over the vector type, run on one path by [`dispatch`]. Implementations must
/// mark `run` `#[inline(always)]` (and everything it calls), so that it compiles inside the
/// path's `#[target_feature]` entry point and the intrinsics inline.
pub trait WithSimd {
    type Output;
    fn run<S: Simd>(self, s: S) -> Self::Output;
}

/// Runs `w` on `path`, or on the scalar path when this CPU lacks it.
pub fn dispatch<W: WithSimd>(path: SimdPath, w: W) -> W::Output {
    #[cfg(target_arch = "x86_64")]
    {
        match path {
            SimdPath::Avx512 => {
                if let Some(s) = Avx512::detect() {
                    return x86::run_avx512(s, w);
                }
            }
            SimdPath::Avx2 => {
                if let Some(s) = Avx2::detect() {
                    return x86::run_avx2(s, w);
                }
            }
            SimdPath::Sse41 => {
                if let Some(s) = Sse41::detect() {
                    return x86::run_sse41(s, w);
                }
            }
            SimdPath::Scalar => {}
        }
    }
    let _ = path;
    scalar::run(w)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Masks over 32 lanes: all, none, alternating, the ends of each 16-lane half, one half.
    const MASKS: [u32; 9] =
        [u32::MAX, 0, 0xa5a5_5a5a, 0x8001_8001, 0x7ffe_fffe, 0x0000_ffff, 0xffff_0000, 0x0001_8000, 0x00ff_ff00];

    /// 16 indices and their mirror (reversed, shifted by one) for the upper 16 lanes.
    fn lanes32(low: [i32; 16]) -> [i32; MAX_LANES] {
        std::array::from_fn(|k| if k < 16 { low[k] } else { low[31 - k].saturating_add(1) })
    }

    #[test]
    fn low_bits_covers_every_lane_count_up_to_32() {
        assert_eq!(low_bits(0), 0);
        assert_eq!(low_bits(1), 1);
        assert_eq!(low_bits(16), 0xffff);
        assert_eq!(low_bits(31), 0x7fff_ffff);
        assert_eq!(low_bits(32), u32::MAX);
    }

    /// A mask through `from_bits` and back.
    struct MaskTrip(u32);

    impl WithSimd for MaskTrip {
        type Output = (usize, u32, bool);
        fn run<S: Simd>(self, s: S) -> Self::Output {
            let m = s.from_bits(self.0);
            (S::LANES, s.bits(m), s.any(m))
        }
    }

    /// Every path keeps the lanes it has and drops the bits above them; on the pairs (AVX2: 16
    /// lanes, AVX-512: 32) bit k lands in the half that holds lane k and comes back in place.
    #[test]
    fn every_path_round_trips_its_lane_masks() {
        for path in SimdPath::ALL.into_iter().filter(|p| p.supported()) {
            for mask in MASKS {
                let (lanes, bits, any) = dispatch(path, MaskTrip(mask));
                assert_eq!(lanes, path.lanes(), "{path:?}");
                assert_eq!(bits, mask & low_bits(lanes), "{path:?} mask {mask:#x}");
                assert_eq!(any, bits != 0, "{path:?} mask {mask:#x}");
            }
        }
    }

    /// `gather4` on `LANES` lanes of `idx` under `mask`, as arrays.
    struct Gather4<'a> {
        table: &'a [[f32; 4]],
        idx: [i32; MAX_LANES],
        mask: u32,
    }

    impl WithSimd for Gather4<'_> {
        type Output = (usize, [[f32; MAX_LANES]; 4]);
        fn run<S: Simd>(self, s: S) -> Self::Output {
            let idx = s.to_i(s.load(&self.idx.map(|i| i as f32)));
            let got = s.gather4(self.table, idx, s.from_bits(self.mask));
            (S::LANES, got.map(|c| s.to_array(c)))
        }
    }

    /// `gather_u32` on `LANES` lanes of `idx` under `mask`, as an array.
    struct Gather32<'a> {
        bytes: &'a [u8],
        idx: [i32; MAX_LANES],
        mask: u32,
    }

    impl WithSimd for Gather32<'_> {
        type Output = (usize, [i32; MAX_LANES]);
        fn run<S: Simd>(self, s: S) -> Self::Output {
            let idx = s.to_i(s.load(&self.idx.map(|i| i as f32)));
            (S::LANES, s.to_array_i(s.gather_u32(self.bytes, idx, s.from_bits(self.mask))))
        }
    }

    /// Every path's 4-byte gather reads little-endian at the index clamped to len − 4 (so the
    /// last voxels' reads stay inside), 0 on masked-off lanes.
    #[test]
    fn every_path_gathers_bytes_as_the_plain_loop_does() {
        let bytes: Vec<u8> = (0..41u32).map(|k| (k * 37 + 11) as u8).collect();
        let idx = lanes32([-5, 0, 37, 40, 7, 8, 1, 35, 12, 20, 3, i32::MIN / 2, 29, 38, 2, 100]);
        for path in SimdPath::ALL.into_iter().filter(|p| p.supported()) {
            for mask in MASKS {
                let (lanes, got) = dispatch(path, Gather32 { bytes: &bytes, idx, mask });
                for k in 0..lanes {
                    let j = idx[k].clamp(0, 37) as usize;
                    let want =
                        if mask & (1 << k) != 0 { i32::from_le_bytes(bytes[j..j + 4].try_into().unwrap()) } else { 0 };
                    assert_eq!(got[k], want, "{path:?} mask {mask:#x} lane {k}");
                }
            }
        }
    }

    /// `gather_u64` on `LANES` lanes of `idx` under `mask`, as arrays.
    struct Gather64<'a> {
        words: &'a [u64],
        idx: [i32; MAX_LANES],
        mask: u32,
    }

    impl WithSimd for Gather64<'_> {
        type Output = (usize, [i32; MAX_LANES], [i32; MAX_LANES]);
        fn run<S: Simd>(self, s: S) -> Self::Output {
            let idx = s.to_i(s.load(&self.idx.map(|i| i as f32)));
            let (lo, hi) = s.gather_u64(self.words, idx, s.from_bits(self.mask));
            (S::LANES, s.to_array_i(lo), s.to_array_i(hi))
        }
    }

    /// Every path's 8-byte gather returns each lane's word, halves in lane order (the x86 paths
    /// gather 4 or 8 lanes at a time and shuffle), indices clamped, masked-off lanes 0.
    #[test]
    fn every_path_gathers_words_as_the_plain_loop_does() {
        let words: Vec<u64> =
            (0..37u64).map(|k| (k + 1) * 0x0101_0101_0101_0101 ^ (k << 40) ^ 0x8000_0000_8000_0000).collect();
        let idx = lanes32([-5, 0, 36, 40, 7, 8, 1, 35, 12, 20, 3, i32::MIN / 2, 29, 18, 2, 100]);
        for path in SimdPath::ALL.into_iter().filter(|p| p.supported()) {
            for mask in MASKS {
                let (lanes, lo, hi) = dispatch(path, Gather64 { words: &words, idx, mask });
                for k in 0..lanes {
                    let w = if mask & (1 << k) != 0 { words[idx[k].clamp(0, 36) as usize] } else { 0 };
                    assert_eq!(
                        (lo[k], hi[k]),
                        (w as u32 as i32, (w >> 32) as u32 as i32),
                        "{path:?} mask {mask:#x} lane {k}"
                    );
                }
            }
        }
    }

    /// Every path's four-channel lookup (row loads and transposes on the x86 paths) is the plain
    /// indexed load, bit for bit: indices clamped into the table, masked-off lanes 0.
    #[test]
    fn every_path_gathers_rows_as_the_plain_loop_does() {
        let table: Vec<[f32; 4]> = (0..37).map(|r| std::array::from_fn(|c| r as f32 + 0.25 * c as f32 + 1.0)).collect();
        let idx = lanes32([-5, 0, 36, 40, 7, 7, 1, 35, 12, 20, 3, i32::MIN / 2, 29, 18, 2, 100]);
        for path in SimdPath::ALL.into_iter().filter(|p| p.supported()) {
            for mask in MASKS {
                let (lanes, got) = dispatch(path, Gather4 { table: &table, idx, mask });
                for k in 0..lanes {
                    let row = table[idx[k].clamp(0, table.len() as i32 - 1) as usize];
                    for c in 0..4 {
                        let want = if mask & (1 << k) != 0 { row[c] } else { 0.0 };
                        assert_eq!(got[c][k].to_bits(), want.to_bits(), "{path:?} mask {mask:#x} lane {k} channel {c}");
                    }
                }
            }
        }
    }
}
