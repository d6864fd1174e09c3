//! Transfer functions: piecewise-linear RGBA control points over the normalized value, baked into
//! a lookup table whose opacities are corrected for the sampling step.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// One control point: value `x` ∈ [0, 1] and straight (not premultiplied) RGBA.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControlPoint {
    pub x: f32,
    pub rgba: [f32; 4],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransferFunction {
    pub name: String,
    /// Sorted by `x`. Opacities are per unit step Δs₀ (one voxel).
    pub points: Vec<ControlPoint>,
}

#[derive(Debug, thiserror::Error)]
pub enum TfError {
    #[error("unknown transfer function '{0}': expected ramp, gray, iso[:LEVEL], translucent, window[:LO:HI], or a .json file")]
    Unknown(String),
    #[error("{path}: cannot read transfer function: {msg}")]
    File { path: String, msg: String },
    #[error("{0}: a transfer function needs at least one control point, with x and RGBA in [0, 1]")]
    Invalid(String),
    #[error("--tf window: {0} suggests no display window (DICOM Window Center/Width); give window:LO:HI in normalized values")]
    NoWindow(String),
    #[error("{name}: {count} control points, more than the {MAX_POINTS} allowed")]
    TooMany { name: String, count: usize },
}

/// The most control points a transfer function may have (an inline one crosses the network).
pub const MAX_POINTS: usize = 256;

/// α' = 1 − (1 − α)^(Δs/Δs₀): opacity for a step `ratio` = Δs/Δs₀ times the reference step.
/// Exact at α = 0 and α = 1.
#[inline]
pub fn opacity_correction(alpha: f32, ratio: f32) -> f32 {
    if alpha <= 0.0 {
        0.0
    } else if alpha >= 1.0 {
        1.0
    } else {
        1.0 - (1.0 - alpha).powf(ratio)
    }
}

/// Opacity per voxel from which `--heuristic auto` treats a transfer function as opaque.
pub const OPAQUE_ALPHA: f32 = 0.5;

impl TransferFunction {
    pub fn new(name: impl Into<String>, mut points: Vec<ControlPoint>) -> Result<Self, TfError> {
        let name = name.into();
        if points.len() > MAX_POINTS {
            return Err(TfError::TooMany { name, count: points.len() });
        }
        let ok = |v: f32| (0.0..=1.0).contains(&v);
        if points.is_empty() || points.iter().any(|p| !ok(p.x) || !p.rgba.iter().all(|&c| ok(c))) {
            return Err(TfError::Invalid(name));
        }
        points.sort_by(|a, b| a.x.total_cmp(&b.x));
        Ok(Self { name, points })
    }

    /// `ramp`, `gray`, `iso[:LEVEL]`, `translucent`, or a JSON file of control points.
    /// The depth heuristic for this transfer function (`--heuristic auto`), and why. Opaque
    /// TFs (some value reaches [`OPAQUE_ALPHA`] per voxel) stop rays in a thin shell, where the
    /// heuristics lie within a voxel of each other and the thesis's relative threshold is as
    /// good as any. Translucent ones spread a ray's color over its depth, and the midpoint of
    /// its non-transparent run warps best. Measured (`eval reproject`, mesh, 5° and 20°, on
    /// marschner-lobb, nested-spheres, sphere and brainsmall), against relative-threshold:
    /// midpoint gains 2.4 dB on average on `translucent` (−0.6 to +9.8) and loses 0.4 on `iso`;
    /// no heuristic gains more than 0.15 on `iso`, and on `ramp` (opaque here) midpoint's +0.4
    /// on average swings from −0.6 to +2.0.
    pub fn suggested_heuristic(&self) -> (reprojection::DepthHeuristic, String) {
        let a_max = self.points.iter().map(|p| p.rgba[3]).fold(0.0, f32::max);
        if a_max >= OPAQUE_ALPHA {
            let why = format!("relative-threshold: opaque, opacity reaches {a_max:.2} per voxel");
            (reprojection::DepthHeuristic::RelativeThreshold, why)
        } else {
            let why = format!("midpoint: translucent, opacity at most {a_max:.2} per voxel");
            (reprojection::DepthHeuristic::Midpoint, why)
        }
    }

    /// `spec` for the volume `vol`: `window` is the volume's own display window (DICOM Window
    /// Center/Width) in `vol`'s normalized values; anything else as [`Self::from_spec`].
    pub fn for_volume(spec: &str, vol: &crate::Volume) -> Result<Self, TfError> {
        if spec != "window" {
            return Self::from_spec(spec);
        }
        let [lo, hi] = vol.window.ok_or_else(|| TfError::NoWindow(vol.name.clone()))?;
        let (scale, offset) = vol.normalization();
        Self::from_spec(&window_spec(lo * scale + offset, hi * scale + offset))
    }

    pub fn from_spec(spec: &str) -> Result<Self, TfError> {
        if spec.ends_with(".json") {
            return Self::load(Path::new(spec));
        }
        if let Some(rest) = spec.strip_prefix("window:") {
            let w = rest.split_once(':').and_then(|(a, b)| Some((a.parse::<f32>().ok()?, b.parse::<f32>().ok()?)));
            let (lo, hi) = w
                .filter(|(lo, hi)| (0.0..1.0).contains(lo) && lo < hi && *hi <= 1.0)
                .ok_or_else(|| TfError::Unknown(spec.into()))?;
            return Self::new(spec, windowed(lo, hi));
        }
        let p = |x: f32, r: f32, g: f32, b: f32, a: f32| ControlPoint { x, rgba: [r, g, b, a] };
        let (name, level) = match spec.split_once(':') {
            Some(("iso", l)) => (
                spec,
                l.parse::<f32>()
                    .ok()
                    .filter(|l| (0.05..=0.95).contains(l))
                    .ok_or_else(|| TfError::Unknown(spec.into()))?,
            ),
            _ => (spec, 0.5),
        };
        let points = match spec.split(':').next().unwrap_or("") {
            // The thesis's linear alpha ramp, with a cool-to-warm color ramp.
            "ramp" => vec![p(0.0, 0.1, 0.2, 0.6, 0.0), p(0.5, 0.9, 0.6, 0.3, 0.5), p(1.0, 1.0, 0.95, 0.8, 1.0)],
            "gray" => vec![p(0.0, 0.0, 0.0, 0.0, 0.0), p(1.0, 1.0, 1.0, 1.0, 0.6)],
            // A sharp step at `level`: isosurface-like.
            "iso" => vec![
                p(0.0, 0.9, 0.85, 0.7, 0.0),
                p(level - 0.02, 0.9, 0.85, 0.7, 0.0),
                p(level + 0.02, 0.95, 0.9, 0.8, 1.0),
                p(1.0, 1.0, 1.0, 1.0, 1.0),
            ],
            "translucent" => vec![
                p(0.0, 0.2, 0.3, 0.8, 0.0),
                p(0.15, 0.2, 0.4, 0.9, 0.0),
                p(0.5, 0.9, 0.5, 0.2, 0.04),
                p(1.0, 1.0, 0.9, 0.6, 0.08),
            ],
            _ => return Err(TfError::Unknown(spec.into())),
        };
        Self::new(name, points)
    }

    /// Loads `{"points": [[x, r, g, b, a], …]}`.
    pub fn load(path: &Path) -> Result<Self, TfError> {
        let name = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|e| TfError::File { path: name.clone(), msg: e.to_string() })?;
        Self::from_json(&name, &text)
    }

    /// Parses `{"points": [[x, r, g, b, a], …]}` (a file's text, or inline points from a client).
    pub fn from_json(name: &str, text: &str) -> Result<Self, TfError> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct File {
            points: Vec<[f32; 5]>,
        }
        let f: File =
            serde_json::from_str(text).map_err(|e| TfError::File { path: name.to_string(), msg: e.to_string() })?;
        let points = f.points.iter().map(|p| ControlPoint { x: p[0], rgba: [p[1], p[2], p[3], p[4]] }).collect();
        Self::new(name, points)
    }

    /// The inline form [`Self::from_json`] reads: what a client sends for a file it has.
    pub fn to_json(&self) -> String {
        let points: Vec<[f32; 5]> =
            self.points.iter().map(|p| [p.x, p.rgba[0], p.rgba[1], p.rgba[2], p.rgba[3]]).collect();
        serde_json::json!({ "points": points }).to_string()
    }

    /// Linear interpolation between control points; constant beyond the ends.
    pub fn eval(&self, x: f32) -> [f32; 4] {
        let pts = &self.points;
        if x <= pts[0].x {
            return pts[0].rgba;
        }
        for w in pts.windows(2) {
            if x <= w[1].x {
                let span = w[1].x - w[0].x;
                let t = if span > 0.0 { (x - w[0].x) / span } else { 1.0 };
                return std::array::from_fn(|k| w[0].rgba[k] + (w[1].rgba[k] - w[0].rgba[k]) * t);
            }
        }
        pts[pts.len() - 1].rgba
    }

    /// Bakes a `size`-entry table for a step of `ratio` = Δs/Δs₀.
    pub fn lut(&self, size: usize, ratio: f32) -> Lut {
        let size = size.max(2);
        let mut rgba = Vec::with_capacity(size);
        let mut alpha_raw = Vec::with_capacity(size);
        for i in 0..size {
            let [r, g, b, a] = self.eval(i as f32 / (size - 1) as f32);
            rgba.push([r, g, b, opacity_correction(a, ratio)]);
            alpha_raw.push(a);
        }
        Lut { rgba, alpha_raw, pairs: None }
    }
}

/// Entries per side of the pre-integrated table: 256² entries, 1.25 MiB as f32 RGBA and `at`, so
/// the SIMD gathers mostly hit L2. A TF change rebuilds it: 11 M sub-steps ([`PairTable::build`]).
pub const PAIR_TABLE_SIZE: usize = 256;

/// A pre-integrated transfer function (Engel, Kraus and Ertl 2001). Entry (f, b) holds the colour
/// and opacity of one full step Δs through a segment whose value runs linearly from f/(n − 1) to
/// b/(n − 1), with the attenuation inside the segment: *premultiplied* RGB and α.
///
/// Lookups are bilinear, as a GPU's texture unit would filter: with nearest entries, 256 bins are
/// coarse enough that a value a rounding error away from a bin edge jumps a whole bin (3/255 of
/// colour was seen between the reference and SIMD paths), and an isosurface shows the bins as
/// bands. Premultiplied, so an entry of zero opacity adds no colour to its neighbours.
#[derive(Clone, Debug, PartialEq)]
pub struct PairTable {
    pub size: usize,
    /// Row-major: entry `front · size + back`.
    pub rgba: Vec<[f32; 4]>,
    /// Where in the step the segment's colour comes from, premultiplied: α times the
    /// visibility-weighted mean position (0 at the front sample, 1 at the back; each sub-step's
    /// part placed by [`mean_position`]). Shading reads the normal there, so a sharp isosurface
    /// is lit where the value crosses it, wherever the samples fall; at the back sample its
    /// normal moves with the sample grid, i.e. with the view (wood-grain in the lighting).
    pub at: Vec<f32>,
}

impl PairTable {
    /// Integrates `lut` (already corrected for the step) over every pair of values. The segment is
    /// cut into 2·|b − f| + 1 sub-steps of constant value, each looked up in `lut` with opacity
    /// 1 − (1 − α)^(1/M). Reading `lut` (not the control points) keeps an entry transparent
    /// wherever `lut` is transparent over the entry's value range, which empty-space skipping
    /// relies on. The diagonal is `lut` itself, so a constant segment is exact.
    pub fn build(lut: &Lut, size: usize) -> Self {
        use rayon::prelude::*;
        let size = size.max(2);
        let n = lut.rgba.len();
        // A sub-step's opacity and where in it its colour comes from depend only on its LUT entry
        // and the sub-step count, 2d + 1 for entries d apart: computed once per (d, entry), 1 M
        // of them, not once per sub-step, 11 M (three transcendentals each, 38 % of the build).
        // The same arithmetic in the same order, so the table is the direct loop's bit for bit.
        let ln_t: Vec<f32> = lut.rgba.iter().map(|e| (1.0 - e[3]).ln()).collect();
        let mut sub = vec![(0f32, 0f32); size * n];
        sub.par_chunks_mut(n).enumerate().skip(1).for_each(|(d, row)| {
            let m = (2 * d + 1) as f32;
            for ((out, e), ln_t) in row.iter_mut().zip(&lut.rgba).zip(&ln_t) {
                if e[3] > 0.0 {
                    let a = if e[3] >= 1.0 { 1.0 } else { 1.0 - (ln_t / m).exp() };
                    *out = (a, mean_position(a));
                }
            }
        });
        let value = |i: usize| i as f32 / (size - 1) as f32;
        let mut rgba = vec![[0f32; 4]; size * size];
        let mut at = vec![0f32; size * size];
        rgba.par_chunks_mut(size).zip(at.par_chunks_mut(size)).enumerate().for_each(|(f, (row, at_row))| {
            for (b, (out, at_out)) in row.iter_mut().zip(at_row.iter_mut()).enumerate() {
                if f == b {
                    let [r, g, b, a] = lut.lookup(value(f));
                    *out = [r * a, g * a, b * a, a];
                    *at_out = a * mean_position(a);
                    continue;
                }
                let m = 2 * f.abs_diff(b) + 1;
                let sub = &sub[f.abs_diff(b) * n..][..n];
                let (vf, vb) = (value(f), value(b));
                let (mut c, mut x, mut trans) = ([0f32; 3], 0f32, 1f32);
                for k in 0..m {
                    let i = lut.index(vf + (vb - vf) * (k as f32 + 0.5) / m as f32);
                    // Zero where the entry is transparent, or its share of the step rounds to
                    // nothing: both add nothing.
                    let (a, pos) = sub[i];
                    if a <= 0.0 {
                        continue;
                    }
                    for (ch, acc) in c.iter_mut().enumerate() {
                        *acc += trans * a * lut.rgba[i][ch];
                    }
                    x += trans * a * (k as f32 + pos) / m as f32;
                    trans *= 1.0 - a;
                }
                *out = [c[0], c[1], c[2], 1.0 - trans];
                *at_out = x;
            }
        });
        Self { size, rgba, at }
    }

    /// The lower bin of a value and the weight of the upper one, clamped to the table.
    #[inline]
    pub fn bin(&self, s: f32) -> (usize, f32) {
        let top = (self.size - 1) as f32;
        let x = (s * top).clamp(0.0, top);
        let i = (x.floor() as usize).min(self.size - 2);
        (i, x - i as f32)
    }

    /// Straight RGB and α of the segment from `front` to `back`, and where in the step it is
    /// shaded (0: the front sample, 1: the back one; ½ where transparent): one bilinear blend
    /// of the entry's five channels, in the order the SIMD and GPU paths use (along `back`,
    /// then `front`).
    #[inline]
    pub fn segment(&self, front: f32, back: f32) -> ([f32; 4], f32) {
        let ((i, fx), (j, fy)) = (self.bin(front), self.bin(back));
        let n = self.size;
        let k = [i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1];
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        let blend = |v: [f32; 4]| lerp(lerp(v[0], v[1], fy), lerp(v[2], v[3], fy), fx);
        let c: [f32; 4] = std::array::from_fn(|ch| blend(k.map(|e| self.rgba[e][ch])));
        let a = c[3];
        if a > 0.0 {
            let at = (blend(k.map(|e| self.at[e])) / a).clamp(0.0, 1.0);
            ([c[0] / a, c[1] / a, c[2] / a, a], at)
        } else {
            ([0.0; 4], 0.5)
        }
    }

    /// The colour of [`Self::segment`].
    #[inline]
    pub fn lookup(&self, front: f32, back: f32) -> [f32; 4] {
        self.segment(front, back).0
    }

    /// Where [`Self::segment`] is shaded.
    #[inline]
    pub fn lookup_at(&self, front: f32, back: f32) -> f32 {
        self.segment(front, back).1
    }

    pub fn bytes(&self) -> usize {
        self.rgba.len() * 20
    }
}

/// Where in a step of constant value and opacity `alpha` its colour comes from, as a fraction
/// of the step: the mean of the visibility-weighted density σe^(−σx) over [0, 1], σ = −ln(1 − α),
/// which is 1/σ − 1/(e^σ − 1). ½ as α → 0 (transparent: the middle), 0 at α = 1 (the front).
/// The pair table sums its sub-steps with it, so a constant segment is exact.
pub fn mean_position(alpha: f32) -> f32 {
    if alpha >= 1.0 {
        return 0.0;
    }
    let sigma = -(1.0 - alpha.max(0.0) as f64).ln();
    if sigma < 1e-3 {
        return (0.5 - sigma / 12.0) as f32;
    }
    (1.0 / sigma - 1.0 / sigma.exp_m1()) as f32
}

/// The opacity of a piece `ratio` times as long as the step a table entry holds: exact for a
/// constant value. ½ (the half step before the first sample) takes a square root, which the SIMD
/// and GPU paths compute the same way.
#[inline]
pub fn piece_alpha(alpha: f32, ratio: f32) -> f32 {
    if alpha <= 0.0 {
        0.0
    } else if alpha >= 1.0 {
        1.0
    } else if ratio == 1.0 {
        alpha
    } else if ratio == 0.5 {
        1.0 - (1.0 - alpha).sqrt()
    } else {
        1.0 - (1.0 - alpha).powf(ratio)
    }
}

/// A baked transfer function: entry `i` holds the value i/(size − 1).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Lut {
    /// Straight RGB and step-corrected α.
    pub rgba: Vec<[f32; 4]>,
    /// α before correction, for MIP.
    pub alpha_raw: Vec<f32>,
    /// The pre-integrated table, when rendering with it.
    pub pairs: Option<PairTable>,
}

impl Lut {
    pub fn len(&self) -> usize {
        self.rgba.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rgba.is_empty()
    }

    /// Index of a normalized value: nearest entry, clamped.
    #[inline]
    pub fn index(&self, s: f32) -> usize {
        let n = self.rgba.len();
        ((s * (n - 1) as f32 + 0.5) as isize).clamp(0, n as isize - 1) as usize
    }

    #[inline]
    pub fn lookup(&self, s: f32) -> [f32; 4] {
        self.rgba[self.index(s)]
    }

    /// Whether every value in [lo, hi] maps to zero opacity (for empty-space skipping). With a
    /// pair table the range widens by one of its bins: a bilinear lookup reads the entries of the
    /// bins around each value, and an entry integrates over its whole bin range.
    pub fn is_transparent(&self, lo: f32, hi: f32) -> bool {
        let bin = self.pairs.as_ref().map_or(0.0, |p| 1.0 / (p.size - 1) as f32);
        self.rgba[self.index(lo - bin)..=self.index(hi + bin)].iter().all(|e| e[3] == 0.0)
    }
}

/// A window spec clamped into [0, 1] (a window wider than the data keeps the data's range),
/// with a minimal width so it stays a ramp.
fn window_spec(lo: f32, hi: f32) -> String {
    let lo = lo.clamp(0.0, 0.99);
    let hi = hi.clamp(lo + 0.01, 1.0);
    format!("window:{lo:.4}:{hi:.4}")
}

/// A radiologist's window as a transfer function: black and clear below `lo`, rising to white
/// at half opacity per voxel at `hi`, and flat above.
fn windowed(lo: f32, hi: f32) -> Vec<ControlPoint> {
    let p = |x: f32, v: f32, a: f32| ControlPoint { x, rgba: [v, v, v, a] };
    let mut points = vec![p(lo, 0.0, 0.0), p(hi, 1.0, 0.5)];
    if lo > 0.0 {
        points.insert(0, p(0.0, 0.0, 0.0));
    }
    if hi < 1.0 {
        points.push(p(1.0, 1.0, 0.5));
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`PairTable::build`] as first written: each sub-step's opacity and position computed
    /// where it is used.
    fn pair_table_direct(lut: &Lut, size: usize) -> PairTable {
        let ln_t: Vec<f32> = lut.rgba.iter().map(|e| (1.0 - e[3]).ln()).collect();
        let value = |i: usize| i as f32 / (size - 1) as f32;
        let (mut rgba, mut at) = (vec![[0f32; 4]; size * size], vec![0f32; size * size]);
        for f in 0..size {
            for b in 0..size {
                let (out, at_out) = (&mut rgba[f * size + b], &mut at[f * size + b]);
                if f == b {
                    let [r, g, b, a] = lut.lookup(value(f));
                    *out = [r * a, g * a, b * a, a];
                    *at_out = a * mean_position(a);
                    continue;
                }
                let m = 2 * f.abs_diff(b) + 1;
                let (vf, vb) = (value(f), value(b));
                let (mut c, mut x, mut trans) = ([0f32; 3], 0f32, 1f32);
                for k in 0..m {
                    let i = lut.index(vf + (vb - vf) * (k as f32 + 0.5) / m as f32);
                    let a = lut.rgba[i][3];
                    if a <= 0.0 {
                        continue;
                    }
                    let a = if a >= 1.0 { 1.0 } else { 1.0 - (ln_t[i] / m as f32).exp() };
                    for (ch, acc) in c.iter_mut().enumerate() {
                        *acc += trans * a * lut.rgba[i][ch];
                    }
                    x += trans * a * (k as f32 + mean_position(a)) / m as f32;
                    trans *= 1.0 - a;
                }
                *out = [c[0], c[1], c[2], 1.0 - trans];
                *at_out = x;
            }
        }
        PairTable { size, rgba, at }
    }

    /// The table's shared sub-steps change nothing: bit for bit the direct loop's, on an opaque
    /// step, a translucent ramp and a TF with opacity 1 entries, at two steps (whose opacity
    /// correction moves every entry) and at a small table and the real size.
    #[test]
    fn the_pair_table_is_the_direct_loops_bit_for_bit() {
        let p = |x: f32, rgba: [f32; 4]| ControlPoint { x, rgba };
        let mixed = TransferFunction::new(
            "mixed",
            vec![p(0.0, [0.0; 4]), p(0.4, [1.0, 0.5, 0.0, 1.0]), p(0.6, [0.0, 0.0, 1.0, 0.02]), p(1.0, [1.0; 4])],
        )
        .unwrap();
        let tfs = ["iso:0.3", "ramp", "translucent"].map(|s| TransferFunction::from_spec(s).unwrap());
        for tf in tfs.iter().chain([&mixed]) {
            let spec = &tf.name;
            for (step, size) in [(1.0, 64), (0.5, 64), (1.7, PAIR_TABLE_SIZE)] {
                let lut = tf.lut(4096, step);
                let (fast, direct) = (PairTable::build(&lut, size), pair_table_direct(&lut, size));
                let bits =
                    |t: &PairTable| t.rgba.iter().flatten().chain(&t.at).map(|v| v.to_bits()).collect::<Vec<_>>();
                assert!(bits(&fast) == bits(&direct), "{spec} at step {step}, {size}²");
            }
        }
    }

    #[test]
    fn opacity_correction_is_exact_at_the_ends_and_composes() {
        for r in [0.25, 0.5, 1.0, 2.0, 7.3] {
            assert_eq!(opacity_correction(0.0, r), 0.0);
            assert_eq!(opacity_correction(1.0, r), 1.0);
        }
        // Two half steps make one full step: 1 − (1 − α')² = α.
        let a = 0.37f32;
        let h = opacity_correction(a, 0.5);
        assert!((1.0 - (1.0 - h) * (1.0 - h) - a).abs() < 1e-6);
        assert_eq!(opacity_correction(a, 1.0), a);
    }

    #[test]
    fn presets_parse_and_bad_specs_fail() {
        for s in ["ramp", "gray", "iso", "iso:0.3", "translucent"] {
            let (h, why) = TransferFunction::from_spec(s).unwrap().suggested_heuristic();
            let want = if s == "translucent" {
                reprojection::DepthHeuristic::Midpoint
            } else {
                reprojection::DepthHeuristic::RelativeThreshold
            };
            assert_eq!(h, want, "{s}: {why}");
            assert!(why.starts_with(h.name()), "{why}");
            let tf = TransferFunction::from_spec(s).unwrap();
            assert!(tf.lut(256, 1.0).rgba.iter().any(|e| e[3] > 0.0), "{s}");
        }
        assert!(TransferFunction::from_spec("rainbow").is_err());
        assert!(TransferFunction::from_spec("iso:2").is_err());
    }

    #[test]
    fn iso_is_a_step_at_its_level() {
        let tf = TransferFunction::from_spec("iso:0.4").unwrap();
        assert_eq!(tf.eval(0.37)[3], 0.0);
        assert_eq!(tf.eval(0.43)[3], 1.0);
        assert!((tf.eval(0.4)[3] - 0.5).abs() < 1e-5);
    }
}
