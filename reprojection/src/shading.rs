//! Shading both sides share: the Blinn–Phong headlight model the ray casters light with, and
//! what deferred shading (thesis 6.2.4, 6.3.2) sends instead of lit color.
//!
//! **Deferred shading.** Lit-at-server bakes the server eye's headlight into the color, so after
//! a warp both the diffuse term and the highlight are wrong. With [`Lighting::Display`] the
//! server composites *unlit* color `C = Σ wᵢ cᵢ` (opacity `A = Σ wᵢ`) and the mean normal
//! `m = Σ wᵢ nᵢ / A`, each `nᵢ` turned toward the server's eye (the model is two-sided). The
//! display lights `C·(kₐ + k_d·|m·v|) + A·k_s·|m·v|^s` with the current eye's view direction `v`
//! at every vsync. `m` is *not* renormalized: where the samples' normals disagree (a noisy MRI
//! isosurface, a thin sheet) `|m| < 1`, and `|m·v| = |Σ wᵢ nᵢ·v| / A` is exactly the mean diffuse
//! cosine while the normals face one side, as they do for views near the server's. A unit `m`
//! there over-brightens by the spread of the normals (measured on brainsmall: 21 dB at the
//! frame's own pose, against 34 dB with the length kept). For a single surface sample it is
//! the ray caster's own result.
//!
//! **Normal bits.** 32 per pixel: the direction octahedral in 2×12 bits, the length in 8. At
//! 2×8 direction bits the worst angular error is about 0.9°: a diffuse error of up to
//! k_d·sin 0.9° ≈ 1.1 % (3 of 255 levels), and several times that through a shininess-24
//! highlight — banding on a smooth isosurface. 2×12 bits leave about 0.06°, a fifth of one
//! 8-bit level of diffuse. The length's 8 bits match the color's. The code 0 means "no
//! normal" (the pixel is lit flat).

use glam::Vec3;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Blinn–Phong with a headlight (H = L = V), two-sided, from central-difference gradients.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Shading {
    pub ambient: f32,
    pub diffuse: f32,
    pub specular: f32,
    /// A whole exponent, so every backend computes the same power by squaring.
    pub shininess: u32,
}

impl Default for Shading {
    fn default() -> Self {
        Self { ambient: 0.3, diffuse: 0.7, specular: 0.25, shininess: 24 }
    }
}

impl Shading {
    /// `(k, spec)`: lit = c·k + spec (unpremultiplied), for `ndl` = |n·v|.
    #[inline(always)]
    pub fn terms(&self, ndl: f32) -> (f32, f32) {
        (self.ambient + self.diffuse * ndl, self.specular * pow_int(ndl, self.shininess))
    }

    /// Lights one deferred pixel: premultiplied unlit `rgba`, its mean normal (length ≤ 1; none:
    /// flat), and the unit direction `v` from the eye to the point. Returns premultiplied RGBA8.
    #[inline(always)]
    pub fn light(&self, rgba: [u8; 4], normal: Option<Vec3>, v: Vec3) -> [u8; 4] {
        let Some(n) = normal else { return rgba };
        let (k, spec) = self.terms(n.dot(v).abs());
        let a = rgba[3] as f32;
        // Premultiplied: the per-sample clamp at 1 becomes a clamp at the pixel's alpha.
        let c = |x: u8| (x as f32 * k + a * spec).min(a).round() as u8;
        [c(rgba[0]), c(rgba[1]), c(rgba[2]), rgba[3]]
    }
}

/// `x^n` by squaring, as every backend computes it.
#[inline(always)]
pub fn pow_int(x: f32, n: u32) -> f32 {
    let (mut r, mut b, mut n) = (1.0f32, x, n);
    while n > 0 {
        if n & 1 == 1 {
            r *= b;
        }
        b *= b;
        n >>= 1;
    }
    r
}

/// Where lighting happens.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Lighting {
    /// The server lights every sample with its eye's headlight; frames carry lit color.
    #[default]
    Server,
    /// Deferred: frames carry unlit color and normals, and the display lights every vsync.
    Display,
}

impl Lighting {
    pub fn name(self) -> &'static str {
        match self {
            Lighting::Server => "server",
            Lighting::Display => "display",
        }
    }
}

impl fmt::Display for Lighting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Lighting {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "server" => Ok(Lighting::Server),
            "display" => Ok(Lighting::Display),
            _ => Err(format!("unknown lighting '{s}' (expected server or display)")),
        }
    }
}

/// How shading estimates the gradient at a point (the normal is its direction).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Gradient {
    /// Central differences along each axis, ±1 voxel: 6 samples.
    #[default]
    Central,
    /// The 8 corners of the cube ±1 voxel around the point: each axis's difference averaged
    /// over the 4 corner pairs, so the estimate is smoothed across the axis too. On noisy data
    /// (MRI) the normal, and with it the lit image, then moves less with the sample grid, i.e.
    /// with the view; it softens detail finer than two voxels.
    Smooth,
}

impl Gradient {
    pub fn name(self) -> &'static str {
        match self {
            Gradient::Central => "central",
            Gradient::Smooth => "smooth",
        }
    }

    /// The smooth estimator's corners: signs per axis of corner `c` (bit a set: +1 on axis a).
    #[inline(always)]
    pub fn corner(c: usize) -> [f32; 3] {
        [0, 1, 2].map(|a| if c >> a & 1 == 1 { 1.0 } else { -1.0 })
    }
}

/// A frame's normal buffer: octahedral 2×16 bits per pixel (x in the low half), 0 = none, and
/// the model to light with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normals {
    pub shading: Shading,
    pub oct: Vec<u32>,
}

const OCT_STEPS: f32 = 4094.0;

/// Packs a mean normal: direction octahedral (12 + 12 bits, codes 1..=4095), length in the top
/// 8 bits (clamped to 1). 0 for a zero or non-finite vector.
pub fn encode_normal(m: Vec3) -> u32 {
    let l1 = m.x.abs() + m.y.abs() + m.z.abs();
    if !(l1 > 1e-20) || !l1.is_finite() {
        return 0;
    }
    let p = m / l1;
    let (mut x, mut y) = (p.x, p.y);
    if p.z < 0.0 {
        // Fold the lower hemisphere over the diagonals.
        (x, y) = ((1.0 - p.y.abs()) * sign(p.x), (1.0 - p.x.abs()) * sign(p.y));
    }
    let q = |v: f32| 1 + ((v.clamp(-1.0, 1.0) * 0.5 + 0.5) * OCT_STEPS).round() as u32;
    let len = (m.length().min(1.0) * 255.0).round() as u32;
    q(x) | (q(y) << 12) | (len.max(1) << 24)
}

/// The mean normal of a code (unit direction × stored length), `None` for 0 (or a code with a
/// zero direction half, which no encoder makes).
#[inline(always)]
pub fn decode_normal(code: u32) -> Option<Vec3> {
    let (qx, qy, len) = (code & 0xfff, (code >> 12) & 0xfff, code >> 24);
    if qx == 0 || qy == 0 {
        return None;
    }
    let f = |q: u32| (q - 1) as f32 / OCT_STEPS * 2.0 - 1.0;
    let (x, y) = (f(qx), f(qy));
    let z = 1.0 - x.abs() - y.abs();
    let (x, y) = if z < 0.0 { ((1.0 - y.abs()) * sign(x), (1.0 - x.abs()) * sign(y)) } else { (x, y) };
    Some(Vec3::new(x, y, z).normalize() * (len as f32 / 255.0))
}

#[inline(always)]
fn sign(v: f32) -> f32 {
    if v >= 0.0 {
        1.0
    } else {
        -1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stated bound: 2×12-bit octahedral codes keep every direction within 0.1° (the worst
    /// case is about 0.06°), in f64 against the unquantized direction; the length within half
    /// of 1/255.
    #[test]
    fn octahedral_normals_round_trip_within_a_tenth_of_a_degree() {
        let mut worst = 0.0f64;
        let mut seed = 0x9e3779b97f4a7c15u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let mut dirs: Vec<glam::DVec3> = (0..20000).map(|_| glam::DVec3::new(next(), next(), next())).collect();
        dirs.extend([
            glam::DVec3::X,
            -glam::DVec3::X,
            glam::DVec3::Y,
            -glam::DVec3::Y,
            glam::DVec3::Z,
            -glam::DVec3::Z,
        ]);
        dirs.push(glam::DVec3::new(1.0, 1.0, -1e-9));
        for d in dirs.into_iter().filter(|d| d.length() > 1e-3) {
            // Lengths from 0.05 to 1.
            let m = d.normalize() * (0.05 + 0.95 * d.length().min(1.0));
            let got = decode_normal(encode_normal(m.as_vec3())).expect("a direction").as_dvec3();
            let err = got.normalize().dot(m.normalize()).clamp(-1.0, 1.0).acos().to_degrees();
            worst = worst.max(err);
            assert!((got.length() - m.length()).abs() <= 0.5 / 255.0 + 1e-6, "{m}: length {}", got.length());
        }
        assert!(worst < 0.1, "worst {worst}°");
        assert_eq!(encode_normal(Vec3::ZERO), 0);
        assert_eq!(encode_normal(Vec3::splat(f32::NAN)), 0);
        assert_eq!(decode_normal(0), None);
    }

    #[test]
    fn lighting_a_flat_pixel_keeps_it_and_a_facing_normal_is_the_full_model() {
        let sh = Shading::default();
        assert_eq!(sh.light([10, 20, 30, 40], None, Vec3::Z), [10, 20, 30, 40]);
        // Facing the eye: c·(ka + kd) + a·ks, clamped at alpha.
        let lit = sh.light([100, 50, 0, 200], Some(Vec3::Z), -Vec3::Z);
        assert_eq!(lit, [150, 100, 50, 200]);
        assert!("display".parse::<Lighting>().is_ok() && "x".parse::<Lighting>().is_err());
    }
}
