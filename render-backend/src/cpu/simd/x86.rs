//! AVX-512 (16 lanes, mask registers; hardware gathers for single floats, scalar loads for the
//! transfer function's rows and the voxels), AVX2 + FMA (8 lanes, gathers; rows loaded) and
//! SSE4.1 (4 lanes; gathers emulated by storing the indices and loading one by one, thesis 5.1.4).
//!
//! SAFETY, for every `unsafe` block in this file: the intrinsics need the ISA of the type whose
//! method runs, and a value of that type exists only through its `detect()`, which returns `None`
//! unless the CPU reports the features. Pointer-taking gathers read `slice.as_ptr()` at indices
//! clamped to the slice first (see `clamp_idx`), so every lane reads inside the slice.
#![allow(clippy::missing_safety_doc)]

use super::{Simd, MAX_LANES};
use std::arch::x86_64::*;

macro_rules! detect_type {
    ($name:ident, $($feat:tt),+) => {
        #[derive(Clone, Copy, Debug)]
        pub struct $name(());
        impl $name {
            /// `Some` only when the CPU supports the instruction set.
            pub fn detect() -> Option<Self> {
                ($(std::arch::is_x86_feature_detected!($feat))&&+).then_some(Self(()))
            }
        }
    };
}

detect_type!(Avx512, "avx512f", "avx512bw", "avx512vl", "avx2", "fma");
detect_type!(Avx2, "avx2", "fma");
detect_type!(Sse41, "sse4.1");

/// Lane indices clamped into `table` for [`Simd::gather4`]'s row loads; `None` for an empty one.
#[inline(always)]
fn row_indices<S: Simd>(s: S, table: &[[f32; 4]], idx: S::I) -> Option<[i32; MAX_LANES]> {
    if table.is_empty() {
        return None;
    }
    Some(s.to_array_i(clamp_idx(s, idx, table.len() as i32 - 1)))
}

/// One 16-byte row of `table` at lane `k` of the clamped indices `i`. A macro, not a closure: a
/// closure would compile without the path's target features, and the load would not inline.
macro_rules! load_row {
    ($table:expr, $i:expr, $k:expr) => {
        _mm_loadu_ps($table.as_ptr().add($i[$k] as usize) as *const f32)
    };
}

/// The 8-byte words of `words` at lanes `k` and `k + 1` of the clamped indices `i`, in one
/// register.
macro_rules! two_words {
    ($words:expr, $i:expr, $k:expr) => {
        _mm_unpacklo_epi64(
            _mm_loadl_epi64($words.as_ptr().add($i[$k] as usize) as *const __m128i),
            _mm_loadl_epi64($words.as_ptr().add($i[$k + 1] as usize) as *const __m128i),
        )
    };
}

/// Indices clamped to [0, max]: the bound that keeps gathers inside their slice.
#[inline(always)]
fn clamp_idx<S: Simd>(s: S, idx: S::I, max: i32) -> S::I {
    s.imin(s.imax(idx, s.splat_i(0)), s.splat_i(max))
}

// ---------------------------------------------------------------------------------------------
// AVX-512

impl Simd for Avx512 {
    const LANES: usize = 16;
    const NAME: &'static str = "avx512";
    type F = __m512;
    type I = __m512i;
    type M = __mmask16;

    #[inline(always)]
    fn splat(self, v: f32) -> __m512 {
        unsafe { _mm512_set1_ps(v) }
    }
    #[inline(always)]
    fn splat_i(self, v: i32) -> __m512i {
        unsafe { _mm512_set1_epi32(v) }
    }
    #[inline(always)]
    fn load(self, v: &[f32; MAX_LANES]) -> __m512 {
        unsafe { _mm512_loadu_ps(v.as_ptr()) }
    }
    #[inline(always)]
    fn to_array(self, v: __m512) -> [f32; MAX_LANES] {
        let mut a = [0f32; MAX_LANES];
        unsafe { _mm512_storeu_ps(a.as_mut_ptr(), v) };
        a
    }
    #[inline(always)]
    fn to_array_i(self, v: __m512i) -> [i32; MAX_LANES] {
        let mut a = [0i32; MAX_LANES];
        unsafe { _mm512_storeu_si512(a.as_mut_ptr() as *mut _, v) };
        a
    }
    #[inline(always)]
    fn add(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_div_ps(a, b) }
    }
    #[inline(always)]
    fn mul_add(self, a: __m512, b: __m512, c: __m512) -> __m512 {
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn min(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_min_ps(a, b) }
    }
    #[inline(always)]
    fn max(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_max_ps(a, b) }
    }
    #[inline(always)]
    fn sqrt(self, a: __m512) -> __m512 {
        unsafe { _mm512_sqrt_ps(a) }
    }
    #[inline(always)]
    fn floor(self, a: __m512) -> __m512 {
        unsafe { _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(a) }
    }
    #[inline(always)]
    fn to_i(self, a: __m512) -> __m512i {
        unsafe { _mm512_cvttps_epi32(a) }
    }
    #[inline(always)]
    fn to_f(self, a: __m512i) -> __m512 {
        unsafe { _mm512_cvtepi32_ps(a) }
    }
    #[inline(always)]
    fn iadd(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_add_epi32(a, b) }
    }
    #[inline(always)]
    fn imul(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_mullo_epi32(a, b) }
    }
    #[inline(always)]
    fn isub(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_sub_epi32(a, b) }
    }
    #[inline(always)]
    fn igt(self, a: __m512i, b: __m512i) -> __mmask16 {
        unsafe { _mm512_cmpgt_epi32_mask(a, b) }
    }
    #[inline(always)]
    fn imin(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_min_epi32(a, b) }
    }
    #[inline(always)]
    fn imax(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_max_epi32(a, b) }
    }
    #[inline(always)]
    fn iand(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_and_si512(a, b) }
    }
    #[inline(always)]
    fn shr(self, a: __m512i, count: __m512i) -> __m512i {
        unsafe { _mm512_srlv_epi32(a, count) }
    }
    #[inline(always)]
    fn lt(self, a: __m512, b: __m512) -> __mmask16 {
        unsafe { _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, b) }
    }
    #[inline(always)]
    fn le(self, a: __m512, b: __m512) -> __mmask16 {
        unsafe { _mm512_cmp_ps_mask::<_CMP_LE_OQ>(a, b) }
    }
    #[inline(always)]
    fn gt(self, a: __m512, b: __m512) -> __mmask16 {
        unsafe { _mm512_cmp_ps_mask::<_CMP_GT_OQ>(a, b) }
    }
    #[inline(always)]
    fn ge(self, a: __m512, b: __m512) -> __mmask16 {
        unsafe { _mm512_cmp_ps_mask::<_CMP_GE_OQ>(a, b) }
    }
    #[inline(always)]
    fn eq(self, a: __m512, b: __m512) -> __mmask16 {
        unsafe { _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(a, b) }
    }
    #[inline(always)]
    fn and(self, a: __mmask16, b: __mmask16) -> __mmask16 {
        a & b
    }
    #[inline(always)]
    fn or(self, a: __mmask16, b: __mmask16) -> __mmask16 {
        a | b
    }
    #[inline(always)]
    fn andnot(self, a: __mmask16, b: __mmask16) -> __mmask16 {
        a & !b
    }
    #[inline(always)]
    fn any(self, m: __mmask16) -> bool {
        m != 0
    }
    #[inline(always)]
    fn bits(self, m: __mmask16) -> u32 {
        m as u32
    }
    #[inline(always)]
    fn from_bits(self, bits: u32) -> __mmask16 {
        bits as u16
    }
    #[inline(always)]
    fn select(self, m: __mmask16, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_mask_blend_ps(m, b, a) }
    }
    #[inline(always)]
    fn select_i(self, m: __mmask16, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_mask_blend_epi32(m, b, a) }
    }
    #[inline(always)]
    fn gather(self, table: &[f32], idx: __m512i, m: __mmask16) -> __m512 {
        let idx = clamp_idx(self, idx, table.len() as i32 - 1);
        unsafe { _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), m, idx, table.as_ptr() as _) }
    }
    /// Sixteen row loads and a transpose in each 128-bit lane, as on AVX2: four 16-lane gathers
    /// of 4 bytes each wait longer on Zen 4 than 16 loads of 16 bytes.
    #[inline(always)]
    fn gather4(self, table: &[[f32; 4]], idx: __m512i, m: __mmask16) -> [__m512; 4] {
        let Some(i) = row_indices(self, table, idx) else { return [self.splat(0.0); 4] };
        // SAFETY: `row_indices` clamps every index into 0..table.len(), and a row is 16 bytes.
        unsafe {
            // a_k holds rows k, k + 4, k + 8, k + 12, one per 128-bit lane.
            macro_rules! quad {
                ($k:expr) => {{
                    let lo = _mm512_castps128_ps512(load_row!(table, i, $k));
                    let lo = _mm512_insertf32x4::<1>(lo, load_row!(table, i, $k + 4));
                    let lo = _mm512_insertf32x4::<2>(lo, load_row!(table, i, $k + 8));
                    _mm512_insertf32x4::<3>(lo, load_row!(table, i, $k + 12))
                }};
            }
            let (a0, a1, a2, a3) = (quad!(0), quad!(1), quad!(2), quad!(3));
            // The 4×4 transpose within each 128-bit lane: lane j of channel c holds rows 4j..4j+3.
            let (t0, t1) = (_mm512_unpacklo_ps(a0, a1), _mm512_unpackhi_ps(a0, a1));
            let (t2, t3) = (_mm512_unpacklo_ps(a2, a3), _mm512_unpackhi_ps(a2, a3));
            [
                _mm512_maskz_mov_ps(m, _mm512_shuffle_ps::<0x44>(t0, t2)),
                _mm512_maskz_mov_ps(m, _mm512_shuffle_ps::<0xEE>(t0, t2)),
                _mm512_maskz_mov_ps(m, _mm512_shuffle_ps::<0x44>(t1, t3)),
                _mm512_maskz_mov_ps(m, _mm512_shuffle_ps::<0xEE>(t1, t3)),
            ]
        }
    }
    /// Sixteen 4-byte loads, as [`Simd::gather_u64`] does.
    #[inline(always)]
    fn gather_u32(self, bytes: &[u8], idx: __m512i, m: __mmask16) -> __m512i {
        let i = self.to_array_i(clamp_idx(self, idx, bytes.len() as i32 - 4));
        // SAFETY: every index is clamped into 0..=len − 4, so each 4-byte read is inside `bytes`.
        unsafe {
            macro_rules! word {
                ($k:expr) => {
                    (bytes.as_ptr().add(i[$k] as usize) as *const i32).read_unaligned()
                };
            }
            macro_rules! four {
                ($k:expr) => {
                    _mm_setr_epi32(word!($k), word!($k + 1), word!($k + 2), word!($k + 3))
                };
            }
            let a = _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(four!(0)), four!(4));
            let b = _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(four!(8)), four!(12));
            _mm512_maskz_mov_epi32(m, _mm512_inserti64x4::<1>(_mm512_castsi256_si512(a), b))
        }
    }
    /// Sixteen 8-byte loads, each split into its halves by truncating moves: as with
    /// [`Simd::gather4`], loads beat two 8-lane gathers on Zen 4.
    #[inline(always)]
    fn gather_u64(self, words: &[u64], idx: __m512i, m: __mmask16) -> (__m512i, __m512i) {
        let i = self.to_array_i(clamp_idx(self, idx, words.len() as i32 - 1));
        // SAFETY: every index is clamped into 0..words.len(); a word is 8 bytes.
        unsafe {
            macro_rules! eight {
                ($k:expr) => {{
                    let a = _mm256_inserti128_si256::<1>(
                        _mm256_castsi128_si256(two_words!(words, i, $k)),
                        two_words!(words, i, $k + 2),
                    );
                    let b = _mm256_inserti128_si256::<1>(
                        _mm256_castsi128_si256(two_words!(words, i, $k + 4)),
                        two_words!(words, i, $k + 6),
                    );
                    _mm512_inserti64x4::<1>(_mm512_castsi256_si512(a), b)
                }};
            }
            let g0 = _mm512_maskz_mov_epi64(m as u8, eight!(0));
            let g1 = _mm512_maskz_mov_epi64((m >> 8) as u8, eight!(8));
            let (lo0, lo1) = (_mm512_cvtepi64_epi32(g0), _mm512_cvtepi64_epi32(g1));
            let hi0 = _mm512_cvtepi64_epi32(_mm512_srli_epi64::<32>(g0));
            let hi1 = _mm512_cvtepi64_epi32(_mm512_srli_epi64::<32>(g1));
            (
                _mm512_inserti64x4::<1>(_mm512_castsi256_si512(lo0), lo1),
                _mm512_inserti64x4::<1>(_mm512_castsi256_si512(hi0), hi1),
            )
        }
    }
}

// ---------------------------------------------------------------------------------------------
// AVX2 + FMA

impl Simd for Avx2 {
    const LANES: usize = 8;
    const NAME: &'static str = "avx2";
    type F = __m256;
    type I = __m256i;
    type M = __m256;

    #[inline(always)]
    fn splat(self, v: f32) -> __m256 {
        unsafe { _mm256_set1_ps(v) }
    }
    #[inline(always)]
    fn splat_i(self, v: i32) -> __m256i {
        unsafe { _mm256_set1_epi32(v) }
    }
    #[inline(always)]
    fn load(self, v: &[f32; MAX_LANES]) -> __m256 {
        unsafe { _mm256_loadu_ps(v.as_ptr()) }
    }
    #[inline(always)]
    fn to_array(self, v: __m256) -> [f32; MAX_LANES] {
        let mut a = [0f32; MAX_LANES];
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) };
        a
    }
    #[inline(always)]
    fn to_array_i(self, v: __m256i) -> [i32; MAX_LANES] {
        let mut a = [0i32; MAX_LANES];
        unsafe { _mm256_storeu_si256(a.as_mut_ptr() as *mut __m256i, v) };
        a
    }
    #[inline(always)]
    fn add(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_div_ps(a, b) }
    }
    #[inline(always)]
    fn mul_add(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn min(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_min_ps(a, b) }
    }
    #[inline(always)]
    fn max(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_max_ps(a, b) }
    }
    #[inline(always)]
    fn sqrt(self, a: __m256) -> __m256 {
        unsafe { _mm256_sqrt_ps(a) }
    }
    #[inline(always)]
    fn floor(self, a: __m256) -> __m256 {
        unsafe { _mm256_floor_ps(a) }
    }
    #[inline(always)]
    fn to_i(self, a: __m256) -> __m256i {
        unsafe { _mm256_cvttps_epi32(a) }
    }
    #[inline(always)]
    fn to_f(self, a: __m256i) -> __m256 {
        unsafe { _mm256_cvtepi32_ps(a) }
    }
    #[inline(always)]
    fn iadd(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_add_epi32(a, b) }
    }
    #[inline(always)]
    fn imul(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_mullo_epi32(a, b) }
    }
    #[inline(always)]
    fn isub(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_sub_epi32(a, b) }
    }
    #[inline(always)]
    fn igt(self, a: __m256i, b: __m256i) -> __m256 {
        unsafe { _mm256_castsi256_ps(_mm256_cmpgt_epi32(a, b)) }
    }
    #[inline(always)]
    fn imin(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_min_epi32(a, b) }
    }
    #[inline(always)]
    fn imax(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_max_epi32(a, b) }
    }
    #[inline(always)]
    fn iand(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_and_si256(a, b) }
    }
    #[inline(always)]
    fn shr(self, a: __m256i, count: __m256i) -> __m256i {
        unsafe { _mm256_srlv_epi32(a, count) }
    }
    #[inline(always)]
    fn lt(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_cmp_ps::<_CMP_LT_OQ>(a, b) }
    }
    #[inline(always)]
    fn le(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_cmp_ps::<_CMP_LE_OQ>(a, b) }
    }
    #[inline(always)]
    fn gt(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_cmp_ps::<_CMP_GT_OQ>(a, b) }
    }
    #[inline(always)]
    fn ge(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_cmp_ps::<_CMP_GE_OQ>(a, b) }
    }
    #[inline(always)]
    fn eq(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_cmp_ps::<_CMP_EQ_OQ>(a, b) }
    }
    #[inline(always)]
    fn and(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_and_ps(a, b) }
    }
    #[inline(always)]
    fn or(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_or_ps(a, b) }
    }
    #[inline(always)]
    fn andnot(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_andnot_ps(b, a) }
    }
    #[inline(always)]
    fn any(self, m: __m256) -> bool {
        unsafe { _mm256_movemask_ps(m) != 0 }
    }
    #[inline(always)]
    fn bits(self, m: __m256) -> u32 {
        unsafe { _mm256_movemask_ps(m) as u32 }
    }
    #[inline(always)]
    fn from_bits(self, bits: u32) -> __m256 {
        unsafe {
            let lane = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
            let b = _mm256_and_si256(_mm256_set1_epi32(bits as i32), lane);
            _mm256_castsi256_ps(_mm256_cmpeq_epi32(b, lane))
        }
    }
    #[inline(always)]
    fn select(self, m: __m256, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_blendv_ps(b, a, m) }
    }
    #[inline(always)]
    fn select_i(self, m: __m256, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_castps_si256(_mm256_blendv_ps(_mm256_castsi256_ps(b), _mm256_castsi256_ps(a), m)) }
    }
    #[inline(always)]
    fn gather(self, table: &[f32], idx: __m256i, m: __m256) -> __m256 {
        let idx = clamp_idx(self, idx, table.len() as i32 - 1);
        unsafe { _mm256_mask_i32gather_ps::<4>(_mm256_setzero_ps(), table.as_ptr() as _, idx, m) }
    }
    /// Eight row loads and a transpose: on Zen 3 this beats four 8-lane gathers.
    #[inline(always)]
    fn gather4(self, table: &[[f32; 4]], idx: __m256i, m: __m256) -> [__m256; 4] {
        let Some(i) = row_indices(self, table, idx) else { return [self.splat(0.0); 4] };
        // SAFETY: `row_indices` clamps every index into 0..table.len(), and a row is 16 bytes.
        unsafe {
            let a0 = _mm256_set_m128(load_row!(table, i, 4), load_row!(table, i, 0));
            let a1 = _mm256_set_m128(load_row!(table, i, 5), load_row!(table, i, 1));
            let a2 = _mm256_set_m128(load_row!(table, i, 6), load_row!(table, i, 2));
            let a3 = _mm256_set_m128(load_row!(table, i, 7), load_row!(table, i, 3));
            let (t0, t1) = (_mm256_unpacklo_ps(a0, a1), _mm256_unpackhi_ps(a0, a1));
            let (t2, t3) = (_mm256_unpacklo_ps(a2, a3), _mm256_unpackhi_ps(a2, a3));
            [
                _mm256_and_ps(_mm256_shuffle_ps::<0x44>(t0, t2), m),
                _mm256_and_ps(_mm256_shuffle_ps::<0xEE>(t0, t2), m),
                _mm256_and_ps(_mm256_shuffle_ps::<0x44>(t1, t3), m),
                _mm256_and_ps(_mm256_shuffle_ps::<0xEE>(t1, t3), m),
            ]
        }
    }
    #[inline(always)]
    fn gather_u32(self, bytes: &[u8], idx: __m256i, m: __m256) -> __m256i {
        let idx = clamp_idx(self, idx, bytes.len() as i32 - 4);
        unsafe {
            _mm256_mask_i32gather_epi32::<1>(_mm256_setzero_si256(), bytes.as_ptr() as _, idx, _mm256_castps_si256(m))
        }
    }
    /// Eight 8-byte loads, their halves picked by a shuffle and put in lane order.
    #[inline(always)]
    fn gather_u64(self, words: &[u64], idx: __m256i, m: __m256) -> (__m256i, __m256i) {
        let i = self.to_array_i(clamp_idx(self, idx, words.len() as i32 - 1));
        // SAFETY: every index is clamped into 0..words.len(); a word is 8 bytes.
        unsafe {
            let mi = _mm256_castps_si256(m);
            // A 64-bit lane is on when its 32-bit mask is: the mask, sign-extended.
            let (m0, m1) = (
                _mm256_cvtepi32_epi64(_mm256_castsi256_si128(mi)),
                _mm256_cvtepi32_epi64(_mm256_extracti128_si256::<1>(mi)),
            );
            let w0 =
                _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(two_words!(words, i, 0)), two_words!(words, i, 2));
            let w1 =
                _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(two_words!(words, i, 4)), two_words!(words, i, 6));
            let g0 = _mm256_castsi256_ps(_mm256_and_si256(w0, m0));
            let g1 = _mm256_castsi256_ps(_mm256_and_si256(w1, m1));
            // Per 128-bit lane [g0 k, g0 k+1, g1 k, g1 k+1]'s halves; 0xD8 puts the 64-bit
            // quarters back in lane order.
            let lo = _mm256_permute4x64_epi64::<0xD8>(_mm256_castps_si256(_mm256_shuffle_ps::<0x88>(g0, g1)));
            let hi = _mm256_permute4x64_epi64::<0xD8>(_mm256_castps_si256(_mm256_shuffle_ps::<0xDD>(g0, g1)));
            (lo, hi)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// SSE4.1

impl Simd for Sse41 {
    const LANES: usize = 4;
    const NAME: &'static str = "sse41";
    type F = __m128;
    type I = __m128i;
    type M = __m128;

    #[inline(always)]
    fn splat(self, v: f32) -> __m128 {
        unsafe { _mm_set1_ps(v) }
    }
    #[inline(always)]
    fn splat_i(self, v: i32) -> __m128i {
        unsafe { _mm_set1_epi32(v) }
    }
    #[inline(always)]
    fn load(self, v: &[f32; MAX_LANES]) -> __m128 {
        unsafe { _mm_loadu_ps(v.as_ptr()) }
    }
    #[inline(always)]
    fn to_array(self, v: __m128) -> [f32; MAX_LANES] {
        let mut a = [0f32; MAX_LANES];
        unsafe { _mm_storeu_ps(a.as_mut_ptr(), v) };
        a
    }
    #[inline(always)]
    fn to_array_i(self, v: __m128i) -> [i32; MAX_LANES] {
        let mut a = [0i32; MAX_LANES];
        unsafe { _mm_storeu_si128(a.as_mut_ptr() as *mut __m128i, v) };
        a
    }
    #[inline(always)]
    fn add(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_div_ps(a, b) }
    }
    #[inline(always)]
    fn mul_add(self, a: __m128, b: __m128, c: __m128) -> __m128 {
        unsafe { _mm_add_ps(_mm_mul_ps(a, b), c) }
    }
    #[inline(always)]
    fn min(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_min_ps(a, b) }
    }
    #[inline(always)]
    fn max(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_max_ps(a, b) }
    }
    #[inline(always)]
    fn sqrt(self, a: __m128) -> __m128 {
        unsafe { _mm_sqrt_ps(a) }
    }
    #[inline(always)]
    fn floor(self, a: __m128) -> __m128 {
        unsafe { _mm_floor_ps(a) }
    }
    #[inline(always)]
    fn to_i(self, a: __m128) -> __m128i {
        unsafe { _mm_cvttps_epi32(a) }
    }
    #[inline(always)]
    fn to_f(self, a: __m128i) -> __m128 {
        unsafe { _mm_cvtepi32_ps(a) }
    }
    #[inline(always)]
    fn iadd(self, a: __m128i, b: __m128i) -> __m128i {
        unsafe { _mm_add_epi32(a, b) }
    }
    #[inline(always)]
    fn imul(self, a: __m128i, b: __m128i) -> __m128i {
        unsafe { _mm_mullo_epi32(a, b) }
    }
    #[inline(always)]
    fn isub(self, a: __m128i, b: __m128i) -> __m128i {
        unsafe { _mm_sub_epi32(a, b) }
    }
    #[inline(always)]
    fn igt(self, a: __m128i, b: __m128i) -> __m128 {
        unsafe { _mm_castsi128_ps(_mm_cmpgt_epi32(a, b)) }
    }
    #[inline(always)]
    fn imin(self, a: __m128i, b: __m128i) -> __m128i {
        unsafe { _mm_min_epi32(a, b) }
    }
    #[inline(always)]
    fn imax(self, a: __m128i, b: __m128i) -> __m128i {
        unsafe { _mm_max_epi32(a, b) }
    }
    #[inline(always)]
    fn iand(self, a: __m128i, b: __m128i) -> __m128i {
        unsafe { _mm_and_si128(a, b) }
    }
    #[inline(always)]
    fn shr(self, a: __m128i, count: __m128i) -> __m128i {
        // No variable shift before AVX2: lane by lane.
        let (a, c) = (self.to_array_i(a), self.to_array_i(count));
        let s = |k: usize| if (0..32).contains(&c[k]) { ((a[k] as u32) >> c[k]) as i32 } else { 0 };
        unsafe { _mm_setr_epi32(s(0), s(1), s(2), s(3)) }
    }
    #[inline(always)]
    fn lt(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_cmplt_ps(a, b) }
    }
    #[inline(always)]
    fn le(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_cmple_ps(a, b) }
    }
    #[inline(always)]
    fn gt(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_cmpgt_ps(a, b) }
    }
    #[inline(always)]
    fn ge(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_cmpge_ps(a, b) }
    }
    #[inline(always)]
    fn eq(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_cmpeq_ps(a, b) }
    }
    #[inline(always)]
    fn and(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_and_ps(a, b) }
    }
    #[inline(always)]
    fn or(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_or_ps(a, b) }
    }
    #[inline(always)]
    fn andnot(self, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_andnot_ps(b, a) }
    }
    #[inline(always)]
    fn any(self, m: __m128) -> bool {
        unsafe { _mm_movemask_ps(m) != 0 }
    }
    #[inline(always)]
    fn bits(self, m: __m128) -> u32 {
        unsafe { _mm_movemask_ps(m) as u32 }
    }
    #[inline(always)]
    fn from_bits(self, bits: u32) -> __m128 {
        unsafe {
            let lane = _mm_setr_epi32(1, 2, 4, 8);
            let b = _mm_and_si128(_mm_set1_epi32(bits as i32), lane);
            _mm_castsi128_ps(_mm_cmpeq_epi32(b, lane))
        }
    }
    #[inline(always)]
    fn select(self, m: __m128, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_blendv_ps(b, a, m) }
    }
    #[inline(always)]
    fn select_i(self, m: __m128, a: __m128i, b: __m128i) -> __m128i {
        unsafe { _mm_castps_si128(_mm_blendv_ps(_mm_castsi128_ps(b), _mm_castsi128_ps(a), m)) }
    }
    #[inline(always)]
    fn gather(self, table: &[f32], idx: __m128i, m: __m128) -> __m128 {
        let (i, on) = (self.to_array_i(idx), self.bits(m));
        let g = |k: usize| if on & (1 << k) != 0 { table[(i[k].max(0) as usize).min(table.len() - 1)] } else { 0.0 };
        unsafe { _mm_setr_ps(g(0), g(1), g(2), g(3)) }
    }
    #[inline(always)]
    fn gather4(self, table: &[[f32; 4]], idx: __m128i, m: __m128) -> [__m128; 4] {
        let Some(i) = row_indices(self, table, idx) else { return [self.splat(0.0); 4] };
        // SAFETY: `row_indices` clamps every index into 0..table.len(), and a row is 16 bytes.
        unsafe {
            let (a0, a1, a2, a3) =
                (load_row!(table, i, 0), load_row!(table, i, 1), load_row!(table, i, 2), load_row!(table, i, 3));
            let (t0, t1) = (_mm_unpacklo_ps(a0, a1), _mm_unpackhi_ps(a0, a1));
            let (t2, t3) = (_mm_unpacklo_ps(a2, a3), _mm_unpackhi_ps(a2, a3));
            [
                _mm_and_ps(_mm_movelh_ps(t0, t2), m),
                _mm_and_ps(_mm_movehl_ps(t2, t0), m),
                _mm_and_ps(_mm_movelh_ps(t1, t3), m),
                _mm_and_ps(_mm_movehl_ps(t3, t1), m),
            ]
        }
    }
    #[inline(always)]
    fn gather_u32(self, bytes: &[u8], idx: __m128i, m: __m128) -> __m128i {
        let (i, on) = (self.to_array_i(idx), self.bits(m));
        let g = |k: usize| {
            if on & (1 << k) == 0 {
                return 0;
            }
            let j = (i[k].max(0) as usize).min(bytes.len() - 4);
            i32::from_le_bytes([bytes[j], bytes[j + 1], bytes[j + 2], bytes[j + 3]])
        };
        unsafe { _mm_setr_epi32(g(0), g(1), g(2), g(3)) }
    }
    #[inline(always)]
    fn gather_u64(self, words: &[u64], idx: __m128i, m: __m128) -> (__m128i, __m128i) {
        let (i, on) = (self.to_array_i(idx), self.bits(m));
        let g = |k: usize| if on & (1 << k) != 0 { words[(i[k].max(0) as usize).min(words.len() - 1)] } else { 0 };
        let (w0, w1, w2, w3) = (g(0), g(1), g(2), g(3));
        let lo = |w: u64| w as u32 as i32;
        let hi = |w: u64| (w >> 32) as u32 as i32;
        unsafe { (_mm_setr_epi32(lo(w0), lo(w1), lo(w2), lo(w3)), _mm_setr_epi32(hi(w0), hi(w1), hi(w2), hi(w3))) }
    }
}

// ---------------------------------------------------------------------------------------------
// Entry points: the generic code compiles inside these, with the path's features enabled. One
// module each: rustc puts every instance of a generic function in its module's codegen unit, so
// with the three in one module the paths' kernels (each the whole ray caster, inlined) were
// optimized by one LLVM thread, and render-backend took 12.6 of CI's 28 minutes to build.

/// A path's entry point and its safe caller, in a module of their own: `$features` enabled,
/// `$lanes` makes the vector type the generic code runs on from the path's token.
macro_rules! entry_point {
    ($path:ident, $token:ident, $features:literal, $lanes:expr) => {
        mod $path {
            use super::{super::WithSimd, $token};

            #[target_feature(enable = $features)]
            unsafe fn entry<W: WithSimd>(s: $token, w: W) -> W::Output {
                w.run($lanes(s))
            }

            /// The token proves the CPU has the features.
            pub(in super::super) fn run<W: WithSimd>(s: $token, w: W) -> W::Output {
                unsafe { entry(s, w) }
            }
        }
    };
}

// AVX-512 and AVX2 run as pairs of vectors (32 and 16 rays a packet): two independent chains of
// loads, so the core works on one while the other waits (AVX2: 23 % faster on Zen 3 than one
// vector; AVX-512: see the README's "Two chains on AVX-512").
entry_point!(avx512, Avx512, "avx512f,avx512bw,avx512vl,avx2,fma", super::super::Pair);
entry_point!(avx2, Avx2, "avx2,fma", super::super::Pair);
entry_point!(sse41, Sse41, "sse4.1", std::convert::identity);

pub(super) use avx2::run as run_avx2;
pub(super) use avx512::run as run_avx512;
pub(super) use sse41::run as run_sse41;
