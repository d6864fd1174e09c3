//! The `cpu` backend (thesis chapter 5): SIMD ray packets in SoA layout, fed from a queue of
//! screen tiles, with empty-space skipping over a macro-cell grid.
//!
//! - [`simd`]: the vector-type layer and run-time path selection (all `unsafe` intrinsics);
//! - [`kernel`]: the packet traversal, generic over the vector type;
//! - [`tiles`]: the tile queue and the workers.
//!
//! The volume is read in its stored type through gathers; the backend's own memory is the LUT,
//! the grid and, for u8 volumes, each voxel's neighbourhood in one word ([`cubes`]; see
//! [`CpuRenderer::resident_bytes`]).

pub mod brick;
pub mod cubes;
mod cut;
mod kernel;
pub mod simd;
pub mod tiles;

pub use simd::SimdPath;
pub use tiles::{Scheduler, TileSize};

use crate::backend::BackendError;
use crate::grid::MacroGrid;
use crate::raycast::layers::{DepthAxis, LayerCount, ProbeBins, Slabs};
use crate::raycast::{FrameSetup, RenderOutput, RenderSettings, RenderStats};
use crate::tf::TransferFunction;
use crate::volume::Volume;
use cut::LaneCut;
use glam::Vec4;
use kernel::{LutSoa, Packet, Scene};
use reprojection::{Camera, DepthBuffer, Frame25D, Layer, MAX_LAYERS};
use simd::{Simd, WithSimd, MAX_LANES};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tiles::{DepthOut, TileTarget};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CpuConfig {
    pub simd: SimdPath,
    /// Worker threads; 0 means one per core.
    pub threads: usize,
    pub tile: TileSize,
    pub scheduler: Scheduler,
    pub empty_space_skipping: bool,
    /// Skipping jumps whole coarse cells where they are empty (`grid::COARSE`), not only macro
    /// cells. Off only to measure it (`bench render --no-skip-tree`).
    pub skip_tree: bool,
    /// A packet's lane takes the tile's next pixel when its ray ends or goes opaque
    /// ([`kernel::Stream`]), where the march allows it ([`kernel::Scene::refills`]); otherwise
    /// a packet runs until its slowest ray ends. The pixels are the same either way. Off by
    /// default: it is slower (lanes at different depths lose the packet's shared cell walls,
    /// skips and cache lines), and whole packets keep 92–98 % of their lanes busy.
    pub lane_refill: bool,
    /// Small u8 volumes rendered trilinear are also held as [`cubes`] (8 bytes a voxel, up to
    /// [`cubes::MAX_BYTES`]), so a sample reads one 8-byte word a lane, not four 4-byte ones.
    /// The pixels are the same either way.
    pub cubes: bool,
}

impl Default for CpuConfig {
    fn default() -> Self {
        Self {
            simd: SimdPath::best(),
            threads: 0,
            tile: TileSize::default(),
            scheduler: Scheduler::Rayon,
            empty_space_skipping: true,
            skip_tree: true,
            lane_refill: false,
            cubes: true,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CpuError {
    #[error("the cpu backend needs 4 to {MAX_VOXEL_BYTES} bytes of voxels (just under 1 GiB: 32-bit gather offsets); {0} has {1}")]
    VolumeSize(String, usize),
}

pub struct CpuRenderer {
    vol: Arc<Volume>,
    settings: RenderSettings,
    lut: LutSoa,
    grid: Option<MacroGrid>,
    cubes: Option<Vec<u64>>,
    cfg: CpuConfig,
    /// Time to build the min/max grid (once per volume).
    pub grid_build_ms: f64,
    /// Cells the grid computed (fewer than all where a time step's grid was seeded).
    pub grid_cells_built: usize,
    /// Time to build the [`cubes`] (once per volume; 0 without them).
    pub cubes_build_ms: f64,
    /// Time of the last transfer-function change (LUT and empty flags).
    pub classify_ms: f64,
}

/// The largest volume the cpu backend takes: gathers use signed 32-bit offsets, and the 16-bit
/// paths scale them by 2.
pub const MAX_VOXEL_BYTES: usize = i32::MAX as usize / 2 - 1;

impl CpuRenderer {
    pub fn new(
        vol: Arc<Volume>,
        tf: &TransferFunction,
        settings: RenderSettings,
        cfg: CpuConfig,
    ) -> Result<Self, CpuError> {
        Self::new_seeded(vol, tf, settings, cfg, None)
    }

    /// As [`Self::new`], the grid rebuilt from `seed` only where the voxels changed.
    pub fn new_seeded(
        vol: Arc<Volume>,
        tf: &TransferFunction,
        settings: RenderSettings,
        cfg: CpuConfig,
        seed: crate::grid::GridSeed<'_>,
    ) -> Result<Self, CpuError> {
        let bytes = vol.voxel_bytes();
        if !(4..=MAX_VOXEL_BYTES).contains(&bytes) {
            return Err(CpuError::VolumeSize(vol.name.clone(), bytes));
        }
        let t = Instant::now();
        let (grid, grid_cells_built) = match cfg.empty_space_skipping.then(|| crate::grid::build_seeded(&vol, seed)) {
            Some((g, n)) => (Some(g), n),
            None => (None, 0),
        };
        let grid_build_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        // Only trilinear samples read them.
        let trilinear = settings.interp == crate::raycast::Interp::Trilinear;
        let cubes = (cfg.cubes && trilinear).then(|| cubes::build(&vol)).flatten();
        let cubes_build_ms = t.elapsed().as_secs_f64() * 1e3;
        let lut = LutSoa::new(&Default::default());
        let mut r = Self {
            vol,
            settings,
            lut,
            grid,
            cubes,
            cfg,
            grid_build_ms,
            grid_cells_built,
            cubes_build_ms,
            classify_ms: 0.0,
        };
        r.set_transfer_function(tf);
        Ok(r)
    }

    /// Rebakes the LUT and the grid's empty flags.
    pub fn set_transfer_function(&mut self, tf: &TransferFunction) {
        let t = Instant::now();
        let lut = self.settings.lut(tf);
        if let Some(g) = &mut self.grid {
            g.classify(&lut);
        }
        self.lut = LutSoa::new(&lut);
        self.classify_ms = t.elapsed().as_secs_f64() * 1e3;
    }

    pub fn grid(&self) -> Option<&MacroGrid> {
        self.grid.as_ref()
    }

    pub fn settings(&self) -> &RenderSettings {
        &self.settings
    }

    pub fn config(&self) -> &CpuConfig {
        &self.cfg
    }

    /// Share of macro cells the transfer function makes invisible.
    pub fn empty_fraction(&self) -> f64 {
        self.grid.as_ref().map_or(0.0, |g| g.empty_fraction())
    }

    /// Memory the backend holds beyond the (borrowed, stored-type) voxels: LUT, grid and cubes.
    pub fn resident_bytes(&self) -> usize {
        self.lut.bytes() + self.grid.as_ref().map_or(0, |g| g.bytes()) + self.cubes_bytes()
    }

    /// Memory of the u8 volume's [`cubes`] (0 where there are none).
    pub fn cubes_bytes(&self) -> usize {
        self.cubes.as_ref().map_or(0, |c| c.len() * 8)
    }

    pub fn render(&self, camera: &Camera) -> RenderOutput {
        self.render_with(camera, &self.settings)
    }

    /// Renders with other settings of the same transfer function and step (e.g. another depth
    /// heuristic); `settings.lut_size` and `step_voxels` must match the ones baked in.
    pub fn render_with(&self, camera: &Camera, settings: &RenderSettings) -> RenderOutput {
        self.render_cut(camera, settings, None, 0).0
    }

    fn render_cut(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        cut: Option<LaneCut>,
        bins: usize,
    ) -> (RenderOutput, Vec<f64>) {
        let vol = &*self.vol;
        let range = crate::raycast::frame_depth_range(vol, camera);
        let mut frame = Frame25D::empty(camera, settings.depth_precision, range);
        let (w, h) = (frame.width as usize, frame.height as usize);
        let slabs = matches!(cut, Some(LaneCut::Slabs { .. }));
        if slabs && settings.layers.max() > 1 {
            frame.layers = (0..settings.layers.max()).map(|_| Layer::new(settings.depth_precision, w * h)).collect();
        }
        let depth = match &mut frame.depth {
            DepthBuffer::U8(d) => DepthOut::U8(d),
            DepthBuffer::U16(d) => DepthOut::U16(d),
        };
        let deferred = settings.shading.filter(|_| settings.deferred());
        let mut oct = vec![0u32; if deferred.is_some() { w * h } else { 0 }];
        let normals = deferred.is_some().then_some(&mut oct[..]);
        let target =
            TileTarget::new(&mut frame.color, depth, normals, w, h, self.cfg.tile).with_layers(&mut frame.layers);
        let mut scene = Scene::new(vol, &self.lut, self.grid.as_ref(), settings);
        scene.coarse = self.cfg.skip_tree;
        scene.cubes = self.cubes.as_deref();
        if let Some(cut) = cut {
            scene = scene.with_cut(cut);
        }
        let hist = std::sync::Mutex::new(vec![0f64; bins]);
        let setup = FrameSetup::new(camera, &range, settings.depth_precision.steps() as f32);
        let totals: [AtomicU64; 5] = Default::default();
        let refill = self.cfg.lane_refill && scene.refills();
        let threads = if self.cfg.threads == 0 { rayon::current_num_threads() } else { self.cfg.threads };
        tiles::run_workers(threads, self.cfg.scheduler, || {
            let job = TileJob { scene: &scene, setup: &setup, target: &target, bins, refill };
            let (st, h) = simd::dispatch(self.cfg.simd, job);
            if bins > 0 {
                let mut all = hist.lock().unwrap_or_else(|p| p.into_inner());
                for (a, b) in all.iter_mut().zip(h) {
                    *a += b;
                }
            }
            totals[0].fetch_add(st.covered_pixels as u64, Ordering::Relaxed);
            totals[1].fetch_add(st.hole_pixels as u64, Ordering::Relaxed);
            totals[2].fetch_add(st.samples, Ordering::Relaxed);
            totals[3].fetch_add(st.lane_slots, Ordering::Relaxed);
            totals[4].fetch_add(st.busy_lanes, Ordering::Relaxed);
        });
        let [covered, holes, samples, lane_slots, busy_lanes] = totals.map(|t| t.into_inner());
        let stats = RenderStats {
            covered_pixels: covered as usize,
            hole_pixels: holes as usize,
            samples,
            lane_slots,
            busy_lanes,
        };
        frame.normals = deferred.map(|shading| reprojection::Normals { shading, oct });
        let hist = hist.into_inner().unwrap_or_else(|p| p.into_inner());
        (RenderOutput { frame, stats, depth_choice: None, layer_choice: None }, hist)
    }
}

#[inline(always)]
fn clip_row<S: Simd>(s: S, p: [S::F; 3], row: Vec4) -> S::F {
    s.add(kernel::dot3(s, p, [s.splat(row.x), s.splat(row.y), s.splat(row.z)]), s.splat(row.w))
}

/// round(clamp(c, 0, 1) · 255), as the reference writes color.
#[inline(always)]
fn to_u8<S: Simd>(s: S, c: S::F) -> S::I {
    let c = s.min(s.max(c, s.splat(0.0)), s.splat(1.0));
    s.to_i(s.floor(s.add(s.mul(c, s.splat(255.0)), s.splat(0.5))))
}

/// Ray setup (thesis Algorithm 2) through the normalized device coordinates `u`, `v` of
/// lanes `valid_bits`, clipped to the volume's box.
#[inline(always)]
fn rays<S: Simd>(
    s: S,
    f: &FrameSetup,
    sc: &Scene,
    u: &[f32; MAX_LANES],
    v: &[f32; MAX_LANES],
    valid_bits: u32,
) -> Packet<S> {
    let (u, v) = (s.load(u), s.load(v));
    // Homogeneous near (z = 0) and far (z = 1) points: inv · (u, v, z, 1).
    let zero = s.splat(0.0);
    let (mut near, mut far) = ([zero; 4], [zero; 4]);
    for r in 0..4 {
        near[r] = s.mul_add(u, s.splat(f.inv[0][r]), s.mul_add(v, s.splat(f.inv[1][r]), s.splat(f.inv[3][r])));
        far[r] = s.add(near[r], s.splat(f.inv[2][r]));
    }
    let (mut o, mut dir) = ([zero; 3], [zero; 3]);
    for r in 0..3 {
        o[r] = s.div(near[r], near[3]);
        dir[r] = s.sub(s.div(far[r], far[3]), o[r]);
    }
    let len = s.sqrt(kernel::dot3(s, dir, dir));
    let mut d = dir;
    for r in 0..3 {
        d[r] = s.div(dir[r], len);
    }
    let (t0, t1) = slab(s, o, d, sc.lo, sc.hi);
    Packet { o, d, t0, t1, hit: s.and(s.from_bits(valid_bits), s.gt(t1, t0)) }
}

/// Where rays `o + t·d` (t ≥ 0) cross the box `lo`..`hi`: empty where t1 ≤ t0. Robust to rays
/// parallel to a face.
#[inline(always)]
fn slab<S: Simd>(s: S, o: [S::F; 3], d: [S::F; 3], lo: [f32; 3], hi: [f32; 3]) -> (S::F, S::F) {
    let (zero, inf, neg_inf) = (s.splat(0.0), s.splat(f32::INFINITY), s.splat(f32::NEG_INFINITY));
    let (mut t0, mut t1) = (zero, inf);
    for a in 0..3 {
        let (lo, hi) = (s.splat(lo[a]), s.splat(hi[a]));
        let inv = s.div(s.splat(1.0), d[a]);
        let (ta, tb) = (s.mul(s.sub(lo, o[a]), inv), s.mul(s.sub(hi, o[a]), inv));
        let parallel = s.eq(d[a], zero);
        let inside = s.and(s.ge(o[a], lo), s.le(o[a], hi));
        let tmin = s.select(parallel, s.select(inside, neg_inf, inf), s.min(ta, tb));
        let tmax = s.select(parallel, s.select(inside, inf, neg_inf), s.max(ta, tb));
        t0 = s.max(t0, tmin);
        t1 = s.min(t1, tmax);
    }
    (t0, t1)
}

/// The normalized device coordinates of pixel (`px`, `py`)'s center, as every cpu ray is set up.
#[inline(always)]
fn ndc(f: &FrameSetup, px: usize, py: usize) -> (f32, f32) {
    let [l, b, vw, vh] = f.vp;
    (2.0 * ((l + px as f32 + 0.5) - l) / vw - 1.0, 2.0 * ((b + vh - py as f32 - 0.5) - b) / vh - 1.0)
}

struct TileJob<'s, 'a> {
    scene: &'s Scene<'a>,
    setup: &'s FrameSetup,
    target: &'s TileTarget<'s>,
    /// The probe's histogram bins (0: no probe).
    bins: usize,
    /// Tiles go through a [`kernel::Stream`] instead of whole packets.
    refill: bool,
}

impl WithSimd for TileJob<'_, '_> {
    /// The worker's statistics and its share of the probe's histogram.
    type Output = (RenderStats, Vec<f64>);

    #[inline(always)]
    fn run<S: Simd>(self, s: S) -> (RenderStats, Vec<f64>) {
        let mut st = RenderStats::default();
        let mut scratch = kernel::Scratch::default();
        scratch.layers.hist = vec![0.0; self.bins];
        while let Some(mut tw) = self.target.next_tile() {
            if self.refill {
                self.stream(s, &mut tw, &mut st, &mut scratch);
                continue;
            }
            // Packets are 2D blocks (4 wide, e.g. 4×4 for 16 lanes): neighbouring rays have similar lengths,
            // so fewer lanes idle while the longest ray finishes, and gathers hit nearby voxels.
            let pw = S::LANES.min(4);
            let ph = S::LANES / pw;
            let t = tw.tile;
            for y in (t.y0..t.y1).step_by(ph) {
                for x in (t.x0..t.x1).step_by(pw) {
                    self.packet(s, x, y, pw, &mut tw, &mut st, &mut scratch);
                }
            }
        }
        (st, scratch.layers.hist)
    }
}

impl TileJob<'_, '_> {
    /// Ray setup (thesis Algorithm 2) for `n` pixels of row `y` from column `x`, traversal, and
    /// the pixels written out.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn packet<S: Simd>(
        &self,
        s: S,
        x: usize,
        y: usize,
        pw: usize,
        tw: &mut tiles::TileWriter,
        st: &mut RenderStats,
        scratch: &mut kernel::Scratch,
    ) {
        let f = self.setup;
        let sc = self.scene;
        let t = tw.tile;
        let (mut u, mut v, mut valid_bits) = ([0f32; MAX_LANES], [0f32; MAX_LANES], 0u32);
        let lane_pixel = |k: usize| (x + k % pw, y + k / pw);
        for k in 0..S::LANES {
            let (px, py) = lane_pixel(k);
            (u[k], v[k]) = ndc(f, px, py);
            if px < t.x1 && py < t.y1 {
                valid_bits |= 1 << k;
            }
        }
        let rays = rays(s, f, sc, &u, &v, valid_bits);
        let (o, d) = (rays.o, rays.d);
        let bits = s.bits(rays.hit);
        if bits == 0 {
            return;
        }
        let r = sc.trace(s, &rays, scratch);
        let mut pixels = [(0, 0); MAX_LANES];
        for (k, p) in pixels.iter_mut().enumerate().take(S::LANES) {
            *p = lane_pixel(k);
        }
        self.write(s, &rays, &r, bits, &pixels, tw, st);
        st.samples += r.samples as u64;
        st.lane_slots += r.steps * S::LANES as u64;
        st.busy_lanes += r.busy;
        let seg = &scratch.layers;
        for l in 0..tw.layer_count().min(MAX_LAYERS) {
            let has = seg.has[l] & bits;
            if has == 0 {
                continue;
            }
            let [r, g, b, a, front, back] = &seg.seg[l];
            let m = s.from_bits(has);
            let (front, back) = (depth_code(s, f, o, d, s.load(front), m), depth_code(s, f, o, d, s.load(back), m));
            let [cr, cg, cb, ca] = rgba_u8(s, [s.load(r), s.load(g), s.load(b), s.load(a)]);
            // Unless too faint for 8 bits, as the reference writes layers.
            for k in (0..S::LANES).filter(|&k| has & (1 << k) != 0 && ca[k] > 0) {
                let (px, py) = lane_pixel(k);
                let rgba = [cr[k] as u8, cg[k] as u8, cb[k] as u8, ca[k] as u8];
                tw.put_layer(px, py, l, rgba, front[k] as u16, back[k] as u16);
            }
        }
    }
}

impl TileJob<'_, '_> {
    /// Lanes `bits` of `r` (the march of `rays`) written to their `pixels`, and counted.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn write<S: Simd>(
        &self,
        s: S,
        rays: &Packet<S>,
        r: &kernel::PacketResult<S>,
        bits: u32,
        pixels: &[(usize, usize); MAX_LANES],
        tw: &mut tiles::TileWriter,
        st: &mut RenderStats,
    ) {
        let f = self.setup;
        st.covered_pixels += bits.count_ones() as usize;
        st.hole_pixels += (bits & !s.bits(r.has_depth)).count_ones() as usize;
        let code = depth_code(s, f, rays.o, rays.d, r.depth_t, r.has_depth);
        let [cr, cg, cb, ca] = rgba_u8(s, r.rgba);
        let mut oct = [0u32; MAX_LANES];
        if self.scene.settings.deferred() {
            let (n, alpha) = (r.normal.map(|c| s.to_array(c)), s.to_array(r.rgba[3]));
            for (k, o) in oct.iter_mut().enumerate().take(S::LANES) {
                // The mean normal: the weighted sum over the ray's opacity.
                let m = glam::Vec3::new(n[0][k], n[1][k], n[2][k]) / alpha[k].max(1e-6);
                *o = reprojection::shading::encode_normal(m);
            }
        }
        for k in 0..S::LANES {
            if bits & (1 << k) != 0 {
                let (px, py) = pixels[k];
                tw.put(px, py, [cr[k] as u8, cg[k] as u8, cb[k] as u8, ca[k] as u8], code[k] as u16, oct[k]);
            }
        }
    }

    /// The tile's pixels through one [`kernel::Stream`], in the plain packets' order (4×4
    /// blocks, row by row): once a share of its lanes ([`REFILL_PARTS`]) have ended their rays, they are
    /// written out and take the next pixels. The last rays of a tile drain as a packet does.
    #[inline(always)]
    fn stream<S: Simd>(&self, s: S, tw: &mut tiles::TileWriter, st: &mut RenderStats, scratch: &mut kernel::Scratch) {
        let (f, sc, t) = (self.setup, self.scene, tw.tile);
        let pw = S::LANES.min(4);
        let ph = S::LANES / pw;
        let blocks_x = (t.x1 - t.x0).div_ceil(pw);
        let total = blocks_x * (t.y1 - t.y0).div_ceil(ph) * S::LANES;
        let pixel_at = |i: usize| {
            let (b, k) = (i / S::LANES, i % S::LANES);
            (t.x0 + (b % blocks_x) * pw + k % pw, t.y0 + (b / blocks_x) * ph + k / pw)
        };
        let all = simd::low_bits(S::LANES);
        let refill_at = (S::LANES / REFILL_PARTS).max(1);
        let mut q = sc.stream(s);
        let mut pixels = [(0, 0); MAX_LANES];
        // Lanes holding a pixel whose ray meets the volume's box, and the next pixel to take.
        let (mut held, mut next) = (0u32, 0usize);
        loop {
            let ended = held & !sc.marching(s, &q);
            if ended.count_ones() as usize >= refill_at || ended == held {
                if ended != 0 {
                    let r = sc.result(s, &q, ended, scratch);
                    self.write(s, &q.r, &r, ended, &pixels, tw, st);
                    held &= !ended;
                }
                sc.compact(s, &mut q, held, scratch);
                let (mut u, mut v, mut fresh, mut free) = ([0f32; MAX_LANES], [0f32; MAX_LANES], 0u32, all & !held);
                while free != 0 && next < total {
                    let (px, py) = pixel_at(next);
                    next += 1;
                    if px < t.x1 && py < t.y1 {
                        let k = free.trailing_zeros() as usize;
                        free &= free - 1;
                        pixels[k] = (px, py);
                        (u[k], v[k]) = ndc(f, px, py);
                        fresh |= 1 << k;
                    }
                }
                if fresh != 0 {
                    let rays = rays(s, f, sc, &u, &v, fresh);
                    sc.load(s, &mut q, &rays, s.from_bits(fresh), scratch);
                    held |= s.bits(rays.hit);
                }
                if held == 0 {
                    if next >= total {
                        break;
                    }
                    continue;
                }
            }
            sc.advance(s, &mut q, scratch);
        }
        st.samples += q.at.samples as u64;
        st.lane_slots += q.at.steps * S::LANES as u64;
        st.busy_lanes += q.at.busy;
    }
}

/// A stream takes new pixels once `LANES / REFILL_PARTS` of its lanes have ended their rays:
/// each refill sets up a whole vector of rays and writes a whole vector of pixels, so waiting
/// for a few amortizes them. Measured (README, "Speed against VTK"), with 16-lane packets: 1, 4,
/// 8 and 12 of 16 lanes are all 1.7–2.5× slower than whole packets; 4 was the least slow.
const REFILL_PARTS: usize = 4;

/// Each channel's lanes as the reference writes color ([`to_u8`]).
#[inline(always)]
fn rgba_u8<S: Simd>(s: S, c: [S::F; 4]) -> [[i32; MAX_LANES]; 4] {
    [
        s.to_array_i(to_u8(s, c[0])),
        s.to_array_i(to_u8(s, c[1])),
        s.to_array_i(to_u8(s, c[2])),
        s.to_array_i(to_u8(s, c[3])),
    ]
}

/// Depth codes of the points at `t` on lanes `m` (0 elsewhere): window z, normalized to the
/// depth range and quantized.
#[inline(always)]
fn depth_code<S: Simd>(s: S, f: &FrameSetup, o: [S::F; 3], d: [S::F; 3], t: S::F, m: S::M) -> [i32; MAX_LANES] {
    let mut p = o;
    for a in 0..3 {
        p[a] = s.add(o[a], s.mul(d[a], t));
    }
    let z = s.div(clip_row(s, p, f.clip_z), clip_row(s, p, f.clip_w));
    let zero = s.splat(0.0);
    let span = f.range.1 - f.range.0;
    let dn = if span > 0.0 { s.div(s.sub(z, s.splat(f.range.0)), s.splat(span)) } else { zero };
    let dn = s.min(s.max(dn, zero), s.splat(1.0));
    let code = s.to_i(s.floor(s.add(s.mul(dn, s.splat(f.steps)), s.splat(1.5))));
    s.to_array_i(s.select_i(m, code, s.splat_i(0)))
}

/// The SIMD packets cut a layered frame as the reference does (`cpu::cut`).
impl crate::backend::LayerCaster for CpuRenderer {
    fn probe(&self, camera: &Camera, settings: &RenderSettings, p: ProbeBins) -> Result<Vec<f64>, BackendError> {
        let one = RenderSettings { layers: LayerCount::One, ..settings.clone() };
        let cut = LaneCut::Histogram { axis: p.axis.0, lo: p.lo, hi: p.hi };
        Ok(self.render_cut(camera, &one, Some(cut), p.bins.max(1)).1)
    }

    fn render_slabs(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        axis: DepthAxis,
        slabs: &Slabs,
    ) -> Result<RenderOutput, BackendError> {
        let cut = LaneCut::Slabs { axis: axis.0, bounds: slabs.cut_bounds() };
        Ok(self.render_cut(camera, settings, Some(cut), 0).0)
    }
}
