//! Two vectors of one instruction set run as one of twice the lanes. A sample's gathers wait on
//! memory, and the next sample of the same rays depends on them; a packet of two independent
//! halves gives the core a second chain to work on while the first waits. Safe code only: every
//! operation is the inner type's, applied to each half.

use super::{Simd, MAX_LANES};

#[derive(Clone, Copy)]
pub struct Pair<S>(pub S);

macro_rules! both {
    ($name:ident, $t:ident, $out:ident) => {
        #[inline(always)]
        fn $name(self, a: Self::$t, b: Self::$t) -> Self::$out {
            (self.0.$name(a.0, b.0), self.0.$name(a.1, b.1))
        }
    };
}

macro_rules! each {
    ($name:ident, $t:ident, $out:ident) => {
        #[inline(always)]
        fn $name(self, a: Self::$t) -> Self::$out {
            (self.0.$name(a.0), self.0.$name(a.1))
        }
    };
}

impl<S: Simd> Pair<S> {
    /// Lanes `L..2L` of `v`, as the inner type loads its first `L`.
    #[inline(always)]
    fn upper(v: &[f32; MAX_LANES]) -> [f32; MAX_LANES] {
        let mut u = [0f32; MAX_LANES];
        u[..S::LANES].copy_from_slice(&v[S::LANES..2 * S::LANES]);
        u
    }
}

impl<S: Simd> Simd for Pair<S> {
    const LANES: usize = {
        assert!(2 * S::LANES <= MAX_LANES, "a pair holds at most MAX_LANES lanes");
        2 * S::LANES
    };
    const NAME: &'static str = S::NAME;
    type F = (S::F, S::F);
    type I = (S::I, S::I);
    type M = (S::M, S::M);

    #[inline(always)]
    fn splat(self, v: f32) -> Self::F {
        let x = self.0.splat(v);
        (x, x)
    }
    #[inline(always)]
    fn splat_i(self, v: i32) -> Self::I {
        let x = self.0.splat_i(v);
        (x, x)
    }
    #[inline(always)]
    fn load(self, v: &[f32; MAX_LANES]) -> Self::F {
        (self.0.load(v), self.0.load(&Self::upper(v)))
    }
    #[inline(always)]
    fn to_array(self, v: Self::F) -> [f32; MAX_LANES] {
        let (mut a, b) = (self.0.to_array(v.0), self.0.to_array(v.1));
        a[S::LANES..2 * S::LANES].copy_from_slice(&b[..S::LANES]);
        a
    }
    #[inline(always)]
    fn to_array_i(self, v: Self::I) -> [i32; MAX_LANES] {
        let (mut a, b) = (self.0.to_array_i(v.0), self.0.to_array_i(v.1));
        a[S::LANES..2 * S::LANES].copy_from_slice(&b[..S::LANES]);
        a
    }

    both!(add, F, F);
    both!(sub, F, F);
    both!(mul, F, F);
    both!(div, F, F);
    #[inline(always)]
    fn mul_add(self, a: Self::F, b: Self::F, c: Self::F) -> Self::F {
        (self.0.mul_add(a.0, b.0, c.0), self.0.mul_add(a.1, b.1, c.1))
    }
    both!(min, F, F);
    both!(max, F, F);
    each!(sqrt, F, F);
    each!(floor, F, F);
    each!(to_i, F, I);
    each!(to_f, I, F);

    both!(iadd, I, I);
    both!(isub, I, I);
    both!(imul, I, I);
    both!(igt, I, M);
    both!(imin, I, I);
    both!(imax, I, I);
    both!(iand, I, I);
    both!(shr, I, I);

    both!(lt, F, M);
    both!(le, F, M);
    both!(gt, F, M);
    both!(ge, F, M);
    both!(eq, F, M);
    both!(and, M, M);
    both!(or, M, M);
    both!(andnot, M, M);
    #[inline(always)]
    fn any(self, m: Self::M) -> bool {
        self.0.any(m.0) || self.0.any(m.1)
    }
    #[inline(always)]
    fn bits(self, m: Self::M) -> u32 {
        self.0.bits(m.0) | self.0.bits(m.1) << S::LANES
    }
    #[inline(always)]
    fn from_bits(self, bits: u32) -> Self::M {
        let low = super::low_bits(S::LANES);
        (self.0.from_bits(bits & low), self.0.from_bits((bits >> S::LANES) & low))
    }
    #[inline(always)]
    fn select(self, m: Self::M, a: Self::F, b: Self::F) -> Self::F {
        (self.0.select(m.0, a.0, b.0), self.0.select(m.1, a.1, b.1))
    }
    #[inline(always)]
    fn select_i(self, m: Self::M, a: Self::I, b: Self::I) -> Self::I {
        (self.0.select_i(m.0, a.0, b.0), self.0.select_i(m.1, a.1, b.1))
    }

    #[inline(always)]
    fn gather(self, table: &[f32], idx: Self::I, m: Self::M) -> Self::F {
        (self.0.gather(table, idx.0, m.0), self.0.gather(table, idx.1, m.1))
    }
    #[inline(always)]
    fn gather4(self, table: &[[f32; 4]], idx: Self::I, m: Self::M) -> [Self::F; 4] {
        let (a, b) = (self.0.gather4(table, idx.0, m.0), self.0.gather4(table, idx.1, m.1));
        [(a[0], b[0]), (a[1], b[1]), (a[2], b[2]), (a[3], b[3])]
    }
    #[inline(always)]
    fn gather_u32(self, bytes: &[u8], idx: Self::I, m: Self::M) -> Self::I {
        (self.0.gather_u32(bytes, idx.0, m.0), self.0.gather_u32(bytes, idx.1, m.1))
    }
    #[inline(always)]
    fn gather_u64(self, words: &[u64], idx: Self::I, m: Self::M) -> (Self::I, Self::I) {
        let (a, b) = (self.0.gather_u64(words, idx.0, m.0), self.0.gather_u64(words, idx.1, m.1));
        ((a.0, b.0), (a.1, b.1))
    }
}
