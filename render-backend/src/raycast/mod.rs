//! Ray casting into 2.5D frames: settings, ray setup (thesis Algorithm 2), the box intersection,
//! the per-frame driver every backend shares, and the scalar reference ray caster.
//!
//! Samples lie at t = t_enter + (k + ½)·Δs for k = 0, 1, … while t < t_exit, where Δs is
//! `step_voxels` times the shortest voxel edge. Every backend uses this same sample grid.
//!
//! With pre-integration a ray composites *pieces* between its n samples instead of the samples:
//! - a half step [t_enter, t₀] at the constant value s₀ (opacity 1 − √(1 − α));
//! - full steps [t_{k−1}, t_k] from s_{k−1} to s_k, from the pair table;
//! - the rest [t_{n−1}, t_exit] at s_{n−1}, a fraction r ∈ (0, 1] of a step (1 − (1 − α)^r).
//!
//! So the pieces cover the ray's whole length, and a constant slab gets its exact opacity at any
//! step. A piece sits where its colour comes from: the table also holds each segment's
//! visibility-weighted mean position ([`crate::tf::PairTable::at`]). The depth heuristics see the
//! piece there, and it is shaded with the normal there, so a sharp isosurface is lit and placed
//! where the value crosses it, not at whichever sample the view's grid puts behind it (at the
//! back sample, brainsmall `iso:0.25` step 1 scored 28.9 dB against step 1/16; here 37.4). The
//! entry and rest pieces, shorter than a step, take a full step's fraction at their constant
//! value: exact for transparent (½) and opaque (0) values, close in between.
//! Empty-space skipping still samples the first
//! sample in an empty cell (its piece may start outside), and after a jump samples s_{k−1}
//! again; the pieces in between lie inside one empty cell and are transparent
//! ([`crate::tf::Lut::is_transparent`] widens the cell's range for this), so the image is the
//! same as without skipping.

pub(crate) mod heuristics;
pub mod layers;
mod reference;

pub use heuristics::DepthTracker;
pub use layers::{LayerCount, Segments};
pub use reference::Reference;

use crate::tf::{Lut, TransferFunction};
use crate::volume::Volume;
use glam::{DVec3, DVec4, Vec4};
use rayon::prelude::*;
use reprojection::{Camera, DepthHeuristic, DepthPrecision, DepthRange, Frame25D};
use serde::{Deserialize, Serialize};

/// A ray that gathers less opacity than this is a hole: it gets no depth.
pub const HOLE_ALPHA: f32 = 1.0 / 255.0;

pub use reprojection::shading::{Gradient, Lighting, Shading};
pub use reprojection::source::{Compositing, Interp, Look};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RenderSettings {
    pub interp: Interp,
    pub compositing: Compositing,
    pub shading: Option<Shading>,
    /// With shading: light each sample here, or composite unlit color and normals for the
    /// display to light (`reprojection::shading`).
    #[serde(default)]
    pub lighting: Lighting,
    /// With shading: how the normal is estimated.
    #[serde(default)]
    pub gradient: Gradient,
    /// Step in units of the shortest voxel edge (Δs₀).
    pub step_voxels: f32,
    pub heuristic: DepthHeuristic,
    /// Accumulated opacity of the `threshold` heuristic.
    pub threshold: f32,
    /// Fraction of the ray's total opacity for `relative-threshold`.
    pub relative_threshold: f32,
    /// Front-to-back stops once accumulated opacity reaches this.
    pub early_termination: f32,
    pub depth_precision: DepthPrecision,
    pub lut_size: usize,
    /// Composite pre-integrated segments between samples instead of the samples themselves
    /// (see the module notes).
    #[serde(default)]
    pub preintegrated: bool,
    /// Quantize depth over the box's depth range, or over the depths the frame holds
    /// ([`Frame25D::fit_depth_range`]), so 8 bits go further.
    #[serde(default)]
    pub depth_range: DepthRangeMode,
    /// Choose 8 or 16 bits per frame from the content's depth range and the step (implies the
    /// content range); `depth_precision` is then ignored.
    #[serde(default)]
    pub depth_bits_auto: bool,
    /// Multi-layer frames ([`layers`]): one layer, k, or chosen per frame.
    #[serde(default)]
    pub layers: LayerCount,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum DepthRangeMode {
    #[default]
    Box,
    Content,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            interp: Interp::Trilinear,
            compositing: Compositing::FrontToBack,
            shading: None,
            lighting: Lighting::Server,
            gradient: Gradient::Central,
            step_voxels: 1.0,
            heuristic: DepthHeuristic::RelativeThreshold,
            threshold: 0.8,
            relative_threshold: 0.8,
            early_termination: 0.99,
            depth_precision: DepthPrecision::Bits8,
            lut_size: 4096,
            preintegrated: false,
            depth_range: DepthRangeMode::Box,
            depth_bits_auto: false,
            layers: LayerCount::One,
        }
    }
}

impl RenderSettings {
    /// What a viewer's own ground truth must match ([`Look`]).
    pub fn look(&self) -> Look {
        Look {
            interp: self.interp,
            compositing: self.compositing,
            shading: self.shading,
            gradient: self.gradient,
            step_voxels: self.step_voxels,
            early_termination: self.early_termination,
            preintegrated: self.preintegrated,
        }
    }

    /// These settings, with their colour rendered as `look` says.
    pub fn with_look(self, look: &Look) -> Self {
        Self {
            interp: look.interp,
            compositing: look.compositing,
            shading: look.shading,
            gradient: look.gradient,
            step_voxels: look.step_voxels,
            early_termination: look.early_termination,
            preintegrated: look.preintegrated,
            ..self
        }
    }

    /// Whether frames carry unlit color and normals.
    pub fn deferred(&self) -> bool {
        self.shading.is_some() && self.lighting == Lighting::Display
    }

    /// Δs in object units for a volume.
    pub fn step(&self, vol: &Volume) -> f32 {
        (vol.unit_step() * self.step_voxels as f64) as f32
    }

    /// The transfer function baked for this step, with its pre-integrated table when used.
    pub fn lut(&self, tf: &TransferFunction) -> Lut {
        let mut lut = tf.lut(self.lut_size, self.step_voxels);
        if self.uses_pairs() {
            lut.pairs = Some(crate::tf::PairTable::build(&lut, crate::tf::PAIR_TABLE_SIZE));
        }
        lut
    }

    /// Whether depth is fitted to the frame's content after rendering (at 16 bits first).
    pub fn fits_depth(&self) -> bool {
        self.depth_bits_auto || self.depth_range == DepthRangeMode::Content
    }

    /// The precision rays are quantized at over the box: 16 bits where depth is fitted to the
    /// content afterwards ([`RenderOutput::settle`]), so the fit starts from fine codes.
    pub fn raw_precision(&self) -> DepthPrecision {
        if self.fits_depth() {
            DepthPrecision::Bits16
        } else {
            self.depth_precision
        }
    }

    /// Whether rays composite pre-integrated pieces (MIP has no segments).
    pub fn uses_pairs(&self) -> bool {
        self.preintegrated && self.compositing == Compositing::FrontToBack
    }
}

/// What one ray produced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayResult {
    /// Premultiplied RGBA.
    pub rgba: [f32; 4],
    /// Whether the ray met the volume's box.
    pub hit: bool,
    /// Ray parameter of the depth point; `None` for a hole.
    pub depth_t: Option<f32>,
    pub samples: u32,
    /// Deferred shading: the opacity-weighted normal (zero where no sample had one).
    pub normal: [f32; 3],
    /// Multi-layer frames: the ray's segments (none when not asked for).
    pub segments: Segments,
}

impl RayResult {
    pub const MISS: Self = Self {
        rgba: [0.0; 4],
        hit: false,
        depth_t: None,
        samples: 0,
        normal: [0.0; 3],
        segments: Segments {
            n: 0,
            seg: [layers::Segment { rgba: [0.0; 4], front_t: 0.0, back_t: 0.0 }; layers::MAX_LAYERS],
        },
    };
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RenderStats {
    /// Pixels whose ray meets the volume's box.
    pub covered_pixels: usize,
    /// Covered pixels whose ray gathered no opacity.
    pub hole_pixels: usize,
    pub samples: u64,
    /// The cpu packets' lanes over the steps of their plain march, and those of them that
    /// marched (0 on other backends and marches): [`Self::lane_occupancy`].
    #[serde(default)]
    pub lane_slots: u64,
    #[serde(default)]
    pub busy_lanes: u64,
}

impl RenderStats {
    pub fn add(&mut self, o: &RenderStats) {
        self.covered_pixels += o.covered_pixels;
        self.hole_pixels += o.hole_pixels;
        self.samples += o.samples;
        self.lane_slots += o.lane_slots;
        self.busy_lanes += o.busy_lanes;
    }

    /// The share of packet lanes that marched, over the steps of the plain march (None where
    /// nothing was counted).
    pub fn lane_occupancy(&self) -> Option<f64> {
        (self.lane_slots > 0).then(|| self.busy_lanes as f64 / self.lane_slots as f64)
    }

    pub fn covered_fraction(&self, pixels: usize) -> f64 {
        self.covered_pixels as f64 / pixels.max(1) as f64
    }

    /// Share of covered pixels without depth.
    pub fn holes_fraction(&self) -> f64 {
        self.hole_pixels as f64 / self.covered_pixels.max(1) as f64
    }
}

pub struct RenderOutput {
    pub frame: Frame25D,
    pub stats: RenderStats,
    /// How the depth range and bits were chosen, where they were fitted to the content.
    pub depth_choice: Option<reprojection::DepthChoice>,
    /// How many layers `--layers auto` kept, and why.
    pub layer_choice: Option<reprojection::LayerChoice>,
}

impl RenderOutput {
    /// What every backend does after casting with [`RenderSettings::raw_precision`]: keeps the
    /// layers `--layers auto` chooses, fits depth to the content where `s` asks, and says why.
    /// `step`: the ray step in object units (the finest depth 8-bit codes need resolve).
    pub fn settle(&mut self, s: &RenderSettings, step: f64) {
        if s.layers == LayerCount::Auto {
            self.layer_choice = Some(self.frame.choose_layers());
        }
        if s.fits_depth() {
            let precision = (!s.depth_bits_auto).then_some(s.depth_precision);
            self.depth_choice = Some(self.frame.fit_depth_range(precision, step));
        }
        if self.layer_choice.is_some() || s.depth_bits_auto {
            self.frame.why = Some(reprojection::FrameChoices {
                layers: self.layer_choice.clone(),
                depth: self.depth_choice.clone().filter(|_| s.depth_bits_auto),
            });
        }
    }
}

/// Slab test, robust to rays parallel to a face (no division by zero) and to origins on a face.
/// Returns the parameter interval inside the box, starting no earlier than the origin.
pub fn intersect_box(o: DVec3, d: DVec3, lo: DVec3, hi: DVec3) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for a in 0..3 {
        if d[a] == 0.0 {
            if o[a] < lo[a] || o[a] > hi[a] {
                return None;
            }
        } else {
            let inv = 1.0 / d[a];
            let (ta, tb) = ((lo[a] - o[a]) * inv, (hi[a] - o[a]) * inv);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    (t1 > t0).then_some((t0, t1))
}

/// The depth range `[a_near, a_far]` of the volume's box in this view ([0, 1] when it is behind
/// the eye).
pub fn frame_depth_range(vol: &Volume, camera: &Camera) -> DepthRange {
    DepthRange::of_box(&camera.view_proj(), vol.box_min(), vol.box_max()).unwrap_or(DepthRange { near: 0.0, far: 1.0 })
}

/// Per-frame constants of ray setup and depth encoding, in f32, shared by the SIMD and GPU ray
/// casters.
pub(crate) struct FrameSetup {
    /// Columns of (P·MV)⁻¹.
    pub inv: [Vec4; 4],
    /// Rows 2 and 3 of P·MV: clip z and w.
    pub clip_z: Vec4,
    pub clip_w: Vec4,
    pub vp: [f32; 4],
    pub range: (f32, f32),
    pub steps: f32,
}

impl FrameSetup {
    pub fn new(cam: &Camera, range: &DepthRange, steps: f32) -> Self {
        let m = cam.view_proj();
        let inv = m.inverse();
        let row = |r: usize| -> Vec4 { DVec4::new(m.col(0)[r], m.col(1)[r], m.col(2)[r], m.col(3)[r]).as_vec4() };
        let v = cam.viewport;
        Self {
            inv: [0, 1, 2, 3].map(|c| inv.col(c).as_vec4()),
            clip_z: row(2),
            clip_w: row(3),
            vp: [v.l as f32, v.b as f32, v.w as f32, v.h as f32],
            range: (range.near as f32, range.far as f32),
            steps,
        }
    }
}

fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Renders a frame with any per-ray function: ray setup, depth encoding and statistics are the
/// same for every backend. Rows go to the current rayon pool.
pub fn render_rays(
    vol: &Volume,
    camera: &Camera,
    precision: DepthPrecision,
    deferred: Option<Shading>,
    layers: usize,
    trace: impl Fn(DVec3, DVec3) -> RayResult + Sync,
) -> RenderOutput {
    render_pixels(vol, camera, precision, deferred, layers, |_, o, d| trace(o, d))
}

/// The ray through each pixel of `camera` (row-major, row 0 on top), as the frame driver
/// casts it.
pub fn pixel_rays(camera: &Camera) -> impl Fn(usize) -> (DVec3, DVec3) + Sync + '_ {
    let inv = camera.view_proj().inverse();
    let w = camera.viewport.width() as usize;
    move |i| camera.ray_through(&inv, camera.viewport.pixel_center((i % w) as u32, (i / w) as u32))
}

/// As [`render_rays`], the per-ray function also given the pixel's index (row-major).
pub fn render_pixels(
    vol: &Volume,
    camera: &Camera,
    precision: DepthPrecision,
    deferred: Option<Shading>,
    layers: usize,
    trace: impl Fn(usize, DVec3, DVec3) -> RayResult + Sync,
) -> RenderOutput {
    let enc = PixelEncoder::new(vol, camera, precision, deferred.is_some());
    let mut frame = Frame25D::empty(camera, precision, enc.range);
    let w = frame.width as usize;
    let mut codes = vec![0u16; frame.pixel_count()];
    // Written only when deferred; the reference is the oracle, not a fast path.
    let mut oct = vec![0u32; frame.pixel_count()];
    let rows: Vec<(RenderStats, Vec<reprojection::Layer>)> = frame
        .color
        .par_chunks_mut(w * 4)
        .zip(codes.par_chunks_mut(w))
        .zip(oct.par_chunks_mut(w))
        .enumerate()
        .map(|(row, ((color, codes), oct))| {
            let mut st = RenderStats::default();
            let mut row_layers: Vec<reprojection::Layer> =
                (0..if layers > 1 { layers } else { 0 }).map(|_| reprojection::Layer::new(precision, w)).collect();
            for col in 0..w {
                let ray = enc.ray(col, row);
                let (o, d) = ray();
                let r = trace(row * w + col, o, d);
                enc.write(&r, &ray, &mut color[col * 4..col * 4 + 4], &mut codes[col], Some(&mut oct[col]), &mut st);
                if !r.hit {
                    continue;
                }
                // Segment k goes to layer k (slabs keep their index), unless too faint for 8 bits.
                for (l, s) in row_layers.iter_mut().zip(r.segments.as_slice()).filter(|(_, s)| to_u8(s.rgba[3]) > 0) {
                    for k in 0..4 {
                        l.color[col * 4 + k] = to_u8(s.rgba[k]);
                    }
                    l.front.set_code(col, enc.code(&ray, s.front_t));
                    l.back.set_code(col, enc.code(&ray, s.back_t));
                }
            }
            (st, row_layers)
        })
        .collect();
    let mut stats = RenderStats::default();
    if layers > 1 {
        frame.layers = (0..layers).map(|_| reprojection::Layer::new(precision, frame.pixel_count())).collect();
    }
    for (row, (st, row_layers)) in rows.into_iter().enumerate() {
        stats.add(&st);
        for (l, r) in frame.layers.iter_mut().zip(row_layers) {
            l.color[row * w * 4..(row + 1) * w * 4].copy_from_slice(&r.color);
            for col in 0..w {
                l.front.set_code(row * w + col, r.front.code(col));
                l.back.set_code(row * w + col, r.back.code(col));
            }
        }
    }
    frame.depth = depth_of_codes(precision, codes);
    frame.normals = deferred.map(|shading| reprojection::Normals { shading, oct });
    RenderOutput { frame, stats, depth_choice: None, layer_choice: None }
}

/// The frame of rays finished elsewhere (sort-last compositing), by pixel index.
pub fn render_results(
    vol: &Volume,
    camera: &Camera,
    s: &RenderSettings,
    result: impl Fn(usize) -> RayResult + Sync,
) -> RenderOutput {
    let mut frame = ResultFrame::new(vol, camera, s);
    frame.write::<()>(None, |i, _| result(i));
    frame.finish()
}

/// A depth buffer of these codes.
fn depth_of_codes(precision: DepthPrecision, codes: Vec<u16>) -> reprojection::DepthBuffer {
    match precision {
        DepthPrecision::Bits16 => reprojection::DepthBuffer::U16(codes),
        DepthPrecision::Bits8 => reprojection::DepthBuffer::U8(codes.into_iter().map(|q| q as u8).collect()),
    }
}

/// Writes finished rays into a frame's pixels: color, depth code, normal and statistics. A
/// pixel's ray is built only to encode a depth, so the pixels the volume does not cover cost
/// nothing there.
struct PixelEncoder<'a> {
    camera: &'a Camera,
    view_proj: glam::DMat4,
    proj_view_inverse: glam::DMat4,
    range: DepthRange,
    precision: DepthPrecision,
    deferred: bool,
}

impl<'a> PixelEncoder<'a> {
    fn new(vol: &Volume, camera: &'a Camera, precision: DepthPrecision, deferred: bool) -> Self {
        let view_proj = camera.view_proj();
        let range = frame_depth_range(vol, camera);
        Self { camera, view_proj, proj_view_inverse: view_proj.inverse(), range, precision, deferred }
    }

    /// Pixel (col, row)'s ray, built once, whoever asks first.
    fn ray(&self, col: usize, row: usize) -> impl Fn() -> (DVec3, DVec3) + '_ {
        let win = self.camera.viewport.pixel_center(col as u32, row as u32);
        let ray = std::cell::OnceCell::new();
        move || *ray.get_or_init(|| self.camera.ray_through(&self.proj_view_inverse, win))
    }

    fn code(&self, ray: &dyn Fn() -> (DVec3, DVec3), t: f32) -> u16 {
        let (o, d) = ray();
        let clip = self.view_proj * (o + d * t as f64).extend(1.0);
        self.precision.quantize(self.range.normalize(clip.z / clip.w))
    }

    /// Writes `r` into one pixel: `color` its 4 bytes, `oct` its normal (deferred only).
    fn write(
        &self,
        r: &RayResult,
        ray: &dyn Fn() -> (DVec3, DVec3),
        color: &mut [u8],
        code: &mut u16,
        oct: Option<&mut u32>,
        st: &mut RenderStats,
    ) {
        st.samples += r.samples as u64;
        if !r.hit {
            return;
        }
        st.covered_pixels += 1;
        for k in 0..4 {
            color[k] = to_u8(r.rgba[k]);
        }
        if let (true, Some(oct)) = (self.deferred, oct) {
            // The mean normal: the weighted sum over the ray's opacity.
            *oct = reprojection::shading::encode_normal(glam::Vec3::from(r.normal) / r.rgba[3].max(1e-6));
        }
        match r.depth_t {
            Some(t) => *code = self.code(ray, t),
            None => st.hole_pixels += 1,
        }
    }
}

/// A one-layer frame written from finished rays in passes over any pixels (sort-last
/// compositing writes every pixel it can finish, then only those that waited on answers).
pub struct ResultFrame<'a> {
    enc: PixelEncoder<'a>,
    frame: Frame25D,
    codes: Vec<u16>,
    /// Empty unless deferred.
    oct: Vec<u32>,
    deferred: Option<Shading>,
    stats: RenderStats,
    /// What [`RenderOutput::settle`] needs on finishing: the settings and the step.
    settle: (RenderSettings, f64),
}

impl<'a> ResultFrame<'a> {
    /// A frame as `s` asks for it: lit or deferred, its depth fitted to the content or not.
    pub fn new(vol: &Volume, camera: &'a Camera, s: &RenderSettings) -> Self {
        let deferred = s.shading.filter(|_| s.deferred());
        let precision = s.raw_precision();
        let enc = PixelEncoder::new(vol, camera, precision, deferred.is_some());
        let frame = Frame25D::empty(camera, precision, enc.range);
        let n = frame.pixel_count();
        let oct = if deferred.is_some() { vec![0; n] } else { Vec::new() };
        let settle = (s.clone(), s.step(vol) as f64);
        Self { enc, frame, codes: vec![0; n], oct, deferred, stats: RenderStats::default(), settle }
    }

    /// Writes each pixel of `pixels` (every pixel, by rows in parallel, when `None`) as
    /// `result(i, pending)` gives it, except a pixel whose call pushed onto `pending`: that one
    /// is left for a later pass, written and counted nowhere. Returns what was pushed, in the
    /// order of `pixels`.
    pub fn write<A: Send>(
        &mut self,
        pixels: Option<&[u32]>,
        result: impl Fn(usize, &mut Vec<A>) -> RayResult + Sync,
    ) -> Vec<A> {
        let w = self.frame.width as usize;
        let enc = &self.enc;
        let Some(pixels) = pixels else {
            let mut oct_rows: Vec<&mut [u32]> =
                if self.oct.is_empty() { vec![] } else { self.oct.chunks_mut(w).collect() };
            oct_rows.resize_with(self.codes.len() / w, || &mut []);
            let rows: Vec<(RenderStats, Vec<A>)> = self
                .frame
                .color
                .par_chunks_mut(w * 4)
                .zip(self.codes.par_chunks_mut(w))
                .zip(oct_rows.into_par_iter())
                .enumerate()
                .map(|(row, ((color, codes), oct))| {
                    let (mut st, mut pending) = (RenderStats::default(), vec![]);
                    for col in 0..w {
                        let before = pending.len();
                        let r = result(row * w + col, &mut pending);
                        if pending.len() == before {
                            let ray = enc.ray(col, row);
                            enc.write(
                                &r,
                                &ray,
                                &mut color[col * 4..col * 4 + 4],
                                &mut codes[col],
                                oct.get_mut(col),
                                &mut st,
                            );
                        }
                    }
                    (st, pending)
                })
                .collect();
            let mut pending = vec![];
            for (st, p) in rows {
                self.stats.add(&st);
                pending.extend(p);
            }
            return pending;
        };
        // Few pixels (those that waited): composited in parallel, written in one pass.
        type Written = (u32, [u8; 4], u16, u32);
        let chunks: Vec<(RenderStats, Vec<Written>, Vec<A>)> = pixels
            .par_chunks(1024)
            .map(|chunk| {
                let (mut st, mut written, mut pending) = (RenderStats::default(), vec![], vec![]);
                for &i in chunk {
                    let before = pending.len();
                    let r = result(i as usize, &mut pending);
                    if pending.len() == before {
                        let (mut color, mut code, mut oct) = ([0u8; 4], 0u16, 0u32);
                        let ray = enc.ray(i as usize % w, i as usize / w);
                        enc.write(&r, &ray, &mut color, &mut code, Some(&mut oct), &mut st);
                        written.push((i, color, code, oct));
                    }
                }
                (st, written, pending)
            })
            .collect();
        let mut pending = vec![];
        for (st, written, p) in chunks {
            self.stats.add(&st);
            for (i, color, code, oct) in written {
                let i = i as usize;
                self.frame.color[i * 4..i * 4 + 4].copy_from_slice(&color);
                self.codes[i] = code;
                if let Some(o) = self.oct.get_mut(i) {
                    *o = oct;
                }
            }
            pending.extend(p);
        }
        pending
    }

    pub fn finish(self) -> RenderOutput {
        let Self { mut frame, codes, oct, deferred, stats, settle, .. } = self;
        frame.depth = depth_of_codes(frame.depth.precision(), codes);
        frame.normals = deferred.map(|shading| reprojection::Normals { shading, oct });
        let mut out = RenderOutput { frame, stats, depth_choice: None, layer_choice: None };
        out.settle(&settle.0, settle.1);
        out
    }
}
