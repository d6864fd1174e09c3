//! One lane, plain Rust: the packet kernel with `LANES = 1`, for CPUs without the others and to
//! test the generic code itself.

use super::{Simd, MAX_LANES};

#[derive(Clone, Copy, Debug, Default)]
pub struct Scalar;

impl Simd for Scalar {
    const LANES: usize = 1;
    const NAME: &'static str = "scalar";
    type F = f32;
    type I = i32;
    type M = bool;

    #[inline(always)]
    fn splat(self, v: f32) -> f32 {
        v
    }
    #[inline(always)]
    fn splat_i(self, v: i32) -> i32 {
        v
    }
    #[inline(always)]
    fn load(self, v: &[f32; MAX_LANES]) -> f32 {
        v[0]
    }
    #[inline(always)]
    fn to_array(self, v: f32) -> [f32; MAX_LANES] {
        let mut a = [0.0; MAX_LANES];
        a[0] = v;
        a
    }
    #[inline(always)]
    fn to_array_i(self, v: i32) -> [i32; MAX_LANES] {
        let mut a = [0; MAX_LANES];
        a[0] = v;
        a
    }
    #[inline(always)]
    fn add(self, a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    fn sub(self, a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    fn mul(self, a: f32, b: f32) -> f32 {
        a * b
    }
    #[inline(always)]
    fn div(self, a: f32, b: f32) -> f32 {
        a / b
    }
    #[inline(always)]
    fn mul_add(self, a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
    #[inline(always)]
    fn min(self, a: f32, b: f32) -> f32 {
        if a < b {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn max(self, a: f32, b: f32) -> f32 {
        if a > b {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn sqrt(self, a: f32) -> f32 {
        a.sqrt()
    }
    #[inline(always)]
    fn floor(self, a: f32) -> f32 {
        a.floor()
    }
    #[inline(always)]
    fn to_i(self, a: f32) -> i32 {
        if a.is_nan() || a >= 2147483648.0 || a < -2147483648.0 {
            i32::MIN
        } else {
            a as i32
        }
    }
    #[inline(always)]
    fn to_f(self, a: i32) -> f32 {
        a as f32
    }
    #[inline(always)]
    fn iadd(self, a: i32, b: i32) -> i32 {
        a.wrapping_add(b)
    }
    #[inline(always)]
    fn imul(self, a: i32, b: i32) -> i32 {
        a.wrapping_mul(b)
    }
    #[inline(always)]
    fn isub(self, a: i32, b: i32) -> i32 {
        a.wrapping_sub(b)
    }
    #[inline(always)]
    fn igt(self, a: i32, b: i32) -> bool {
        a > b
    }
    #[inline(always)]
    fn imin(self, a: i32, b: i32) -> i32 {
        a.min(b)
    }
    #[inline(always)]
    fn imax(self, a: i32, b: i32) -> i32 {
        a.max(b)
    }
    #[inline(always)]
    fn iand(self, a: i32, b: i32) -> i32 {
        a & b
    }
    #[inline(always)]
    fn shr(self, a: i32, count: i32) -> i32 {
        if (0..32).contains(&count) {
            ((a as u32) >> count) as i32
        } else {
            0
        }
    }
    #[inline(always)]
    fn lt(self, a: f32, b: f32) -> bool {
        a < b
    }
    #[inline(always)]
    fn le(self, a: f32, b: f32) -> bool {
        a <= b
    }
    #[inline(always)]
    fn gt(self, a: f32, b: f32) -> bool {
        a > b
    }
    #[inline(always)]
    fn ge(self, a: f32, b: f32) -> bool {
        a >= b
    }
    #[inline(always)]
    fn eq(self, a: f32, b: f32) -> bool {
        a == b
    }
    #[inline(always)]
    fn and(self, a: bool, b: bool) -> bool {
        a & b
    }
    #[inline(always)]
    fn or(self, a: bool, b: bool) -> bool {
        a | b
    }
    #[inline(always)]
    fn andnot(self, a: bool, b: bool) -> bool {
        a & !b
    }
    #[inline(always)]
    fn any(self, m: bool) -> bool {
        m
    }
    #[inline(always)]
    fn bits(self, m: bool) -> u32 {
        m as u32
    }
    #[inline(always)]
    fn from_bits(self, bits: u32) -> bool {
        bits & 1 != 0
    }
    #[inline(always)]
    fn select(self, m: bool, a: f32, b: f32) -> f32 {
        if m {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn select_i(self, m: bool, a: i32, b: i32) -> i32 {
        if m {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn gather(self, table: &[f32], idx: i32, m: bool) -> f32 {
        if m {
            table[(idx.max(0) as usize).min(table.len() - 1)]
        } else {
            0.0
        }
    }
    #[inline(always)]
    fn gather_u32(self, bytes: &[u8], idx: i32, m: bool) -> i32 {
        if !m {
            return 0;
        }
        let i = (idx.max(0) as usize).min(bytes.len() - 4);
        i32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]])
    }
    #[inline(always)]
    fn gather_u64(self, words: &[u64], idx: i32, m: bool) -> (i32, i32) {
        if !m {
            return (0, 0);
        }
        let w = words[(idx.max(0) as usize).min(words.len() - 1)];
        (w as u32 as i32, (w >> 32) as u32 as i32)
    }
}

/// The scalar path's entry point, in this module's codegen unit (see the x86 entry points).
pub(super) fn run<W: super::WithSimd>(w: W) -> W::Output {
    w.run(Scalar)
}
