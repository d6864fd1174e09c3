//! The `gpu` backend: a WGSL compute ray caster, one invocation per pixel, over the volume in a 3D
//! texture with hardware trilinear filtering and the transfer function in a texture. It computes
//! what the reference computes (same sample grid, compositing, early termination, empty-space
//! skipping and depth heuristics) and returns the same [`Frame25D`], multi-layer frames and
//! their probe included (`raycast.wgsl`'s `cut_*`, as `cpu::cut` cuts the SIMD lanes).
//!
//! Texture formats: u8 volumes are `R8Unorm` (exact: it is how the CPU normalizes them); u16 and
//! f32 volumes are normalized and stored as `R32Float` where the adapter can filter it
//! (`FLOAT32_FILTERABLE`), else `R16Float` (11 significant bits).

use crate::backend::BackendError;
use crate::grid::MacroGrid;
use crate::raycast::layers::{DepthAxis, LayerCount, ProbeBins, Slabs};
use crate::raycast::HOLE_ALPHA;
use crate::raycast::{frame_depth_range, Compositing, FrameSetup, Interp, RenderOutput, RenderSettings, RenderStats};
use crate::tf::TransferFunction;
use crate::volume::{Volume, VoxelData};
use bytemuck::Zeroable;
use reprojection::gpu::{GpuContext, GpuError, PassTimer};
use reprojection::{Camera, DepthBuffer, DepthHeuristic, Frame25D, Layer};
use std::sync::{Arc, Mutex};
use std::time::Instant;

const WORKGROUP: u32 = 8;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GpuConfig {
    pub empty_space_skipping: bool,
}

impl Default for GpuConfig {
    fn default() -> Self {
        Self { empty_space_skipping: true }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum GpuRenderError {
    #[error(transparent)]
    Gpu(#[from] GpuError),
    #[error("{name}: dims {dims:?} exceed this adapter's 3D texture limit of {limit} texels per side")]
    VolumeTooLarge { name: String, dims: [usize; 3], limit: u32 },
    #[error("a {size}-entry transfer-function table exceeds this adapter's 2D texture limit of {limit}")]
    LutTooLarge { size: usize, limit: u32 },
    #[error("a {w}x{h} frame needs {bytes} bytes of output buffer, over this adapter's limit of {limit}")]
    FrameTooLarge { w: u32, h: u32, bytes: u64, limit: u64 },
}

/// Time of one frame.
#[derive(Clone, Copy, Debug, Default)]
pub struct GpuTiming {
    /// The compute pass on the GPU, from timestamp queries (`None` without them).
    pub gpu_ms: Option<f64>,
    /// Upload of the per-frame constants, dispatch, read-back and conversion, on the CPU clock.
    pub wall_ms: f64,
}

/// The camera's constants, which change every frame; keep in sync with `View` in raycast.wgsl.
/// A read-only storage buffer, not a uniform: lavapipe compiles a shader variant for every new
/// set of uniform values that steer branches, which cost seconds a frame on a moving head. The
/// volume's constants ([`Params`]) stay uniform, where their inlining pays.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct View {
    inv: [[f32; 4]; 4],
    clip_z: [f32; 4],
    clip_w: [f32; 4],
    viewport: [f32; 4],
    depth: [f32; 4],
    /// Multi-layer frames: cut mode ([`Cut`]), bounds, probe bins, layers.
    cut: [u32; 4],
    /// Eye depth of an object-space point: one row of the model-view (`DepthAxis`).
    axis: [f32; 4],
    /// The slabs' bounds, ascending (at most `MAX_LAYERS − 1`).
    bounds: [[f32; 4]; 2],
    /// The probe's eye-depth range: lo, hi.
    hist: [f32; 4],
}

/// How a frame's rays are cut, as `cpu::cut::LaneCut` cuts the SIMD packets'.
#[derive(Clone, Copy, Debug)]
enum Cut<'a> {
    None,
    /// Every ray at these eye depths, into `layers` layers.
    Slabs {
        axis: DepthAxis,
        bounds: &'a [f32],
        layers: usize,
    },
    /// The probe: every contribution's opacity, binned by eye depth.
    Histogram(ProbeBins),
}

impl Cut<'_> {
    fn layers(&self) -> usize {
        match *self {
            Cut::Slabs { layers, .. } => layers,
            _ => 0,
        }
    }

    fn bins(&self) -> usize {
        match *self {
            Cut::Histogram(p) => p.bins,
            _ => 0,
        }
    }
}

/// The probe's histogram is summed in fixed point (WGSL has no float atomics): 2^-24 of opacity
/// per unit, 64 bits a bin. A contribution is off by at most 2^-25, and a bin holds 2^40 rays'
/// worth. Keep in sync with `HIST_SCALE` in raycast.wgsl.
const HIST_SCALE: f64 = 16_777_216.0;

/// The volume's and the settings' constants; keep in sync with `Params` in raycast.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    lo: [f32; 4],
    hi: [f32; 4],
    vscale: [f32; 4],
    voff: [f32; 4],
    dims: [f32; 4],
    voxel: [f32; 4],
    shading: [f32; 4],
    thr: [f32; 4],
    cfg: [u32; 4],
    grid: [u32; 4],
    extra: [u32; 4],
}

/// Output buffers, kept while a frame fits them (a layered frame's probe and the frame itself
/// share them).
struct FrameBuffers {
    pixels: u64,
    layers: u64,
    bins: u64,
    bind: wgpu::BindGroup,
    color: wgpu::Buffer,
    depth: wgpu::Buffer,
    /// Covered, holes, samples (low, high), then the probe's bins (low, high).
    stats: wgpu::Buffer,
    /// Deferred shading's normal codes (written only when deferred).
    normals: wgpu::Buffer,
    /// Per layer, a plane of colors, and one of front | back << 16 codes.
    layer_color: wgpu::Buffer,
    layer_depth: wgpu::Buffer,
    staging: wgpu::Buffer,
}

impl FrameBuffers {
    fn fits(&self, pixels: u64, layers: u64, bins: u64) -> bool {
        pixels <= self.pixels && layers <= self.layers && bins <= self.bins
    }
}

/// The ray caster's shader, bind group layout and pipeline: the same for every volume and
/// settings, so built once per device ([`GpuContext::shared`]).
struct Raycast {
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::ComputePipeline,
}

impl Raycast {
    fn new(device: &wgpu::Device) -> Self {
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("raycast.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("raycast.wgsl").into()),
        });
        let entry = |binding, ty| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty,
            count: None,
        };
        let storage = |read_only| wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("raycast"),
            entries: &[
                entry(
                    0,
                    wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                ),
                entry(
                    1,
                    wgpu::BindingType::Texture {
                        // Every format `upload_volume` picks is filterable on this device.
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D3,
                        multisampled: false,
                    },
                ),
                entry(2, wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering)),
                entry(
                    3,
                    wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: false },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                ),
                entry(4, storage(true)),
                entry(5, storage(false)),
                entry(6, storage(false)),
                entry(7, storage(false)),
                entry(8, storage(false)),
                entry(
                    9,
                    wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: false },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                ),
                entry(10, storage(true)),
                // Eight storage buffers in all: WebGPU's minimum per stage.
                entry(11, storage(false)),
                entry(12, storage(false)),
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("raycast"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("raycast"),
            layout: Some(&pl),
            module: &shader,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        Self { layout, pipeline }
    }
}

pub struct GpuRenderer {
    ctx: GpuContext,
    vol: Arc<Volume>,
    settings: RenderSettings,
    cfg: GpuConfig,
    grid: Option<MacroGrid>,
    /// Cells the grid computed (fewer than all where a time step's grid was seeded).
    pub grid_cells_built: usize,
    raycast: Arc<Raycast>,
    volume: wgpu::Texture,
    sampler: wgpu::Sampler,
    lut: wgpu::Texture,
    /// The pair table (1×1 when not pre-integrated).
    pairs: wgpu::Texture,
    empty: wgpu::Buffer,
    params: wgpu::Buffer,
    view: wgpu::Buffer,
    frame: Mutex<Option<FrameBuffers>>,
    timer: Option<PassTimer>,
    /// Volume upload time (once per volume).
    pub upload_ms: f64,
}

impl GpuRenderer {
    pub fn grid(&self) -> Option<&MacroGrid> {
        self.grid.as_ref()
    }

    pub fn new(
        ctx: &GpuContext,
        vol: Arc<Volume>,
        tf: &TransferFunction,
        settings: RenderSettings,
        cfg: GpuConfig,
    ) -> Result<Self, GpuRenderError> {
        Self::new_seeded(ctx, vol, tf, settings, cfg, None)
    }

    /// As [`Self::new`], the grid rebuilt from `seed` only where the voxels changed.
    pub fn new_seeded(
        ctx: &GpuContext,
        vol: Arc<Volume>,
        tf: &TransferFunction,
        settings: RenderSettings,
        cfg: GpuConfig,
        seed: crate::grid::GridSeed<'_>,
    ) -> Result<Self, GpuRenderError> {
        let device = &ctx.device;
        let limits = device.limits();
        if vol.dims.iter().any(|&d| d > limits.max_texture_dimension_3d as usize) {
            return Err(GpuRenderError::VolumeTooLarge {
                name: vol.name.clone(),
                dims: vol.dims,
                limit: limits.max_texture_dimension_3d,
            });
        }
        if settings.lut_size.max(2) > limits.max_texture_dimension_2d as usize {
            return Err(GpuRenderError::LutTooLarge {
                size: settings.lut_size,
                limit: limits.max_texture_dimension_2d,
            });
        }
        let t = Instant::now();
        let volume = upload_volume(ctx, &vol);
        let upload_ms = t.elapsed().as_secs_f64() * 1e3;
        // One pipeline per device: settings and volume are bound, not compiled in, so a
        // renderer per volume or time step compiles nothing (0.3 s each on lavapipe).
        let raycast = ctx.shared(Raycast::new);
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("volume"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        // Tables read with textureLoad: RGBA f32, no filtering.
        let table = |label, width, height| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Rgba32Float,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            })
        };
        let lut = table("transfer function", settings.lut_size.max(2) as u32, 2);
        let pair_size = if settings.uses_pairs() { crate::tf::PAIR_TABLE_SIZE as u32 } else { 1 };
        // Rows [0, n): premultiplied RGBA; rows [n, 2n): `PairTable::at` in x.
        let pairs = table("pre-integrated transfer function", pair_size, 2 * pair_size);
        let (grid, grid_cells_built) = match cfg.empty_space_skipping.then(|| crate::grid::build_seeded(&vol, seed)) {
            Some((g, n)) => (Some(g), n),
            None => (None, 0),
        };
        let empty = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("empty macro cells"),
            size: 4 * grid.as_ref().map_or(1, |g| g.empty.len()) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let params = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("raycast params"),
            size: std::mem::size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let view = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("raycast view"),
            size: std::mem::size_of::<View>() as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut r = Self {
            ctx: ctx.clone(),
            vol,
            settings,
            cfg,
            grid,
            grid_cells_built,
            raycast,
            volume,
            sampler,
            lut,
            pairs,
            empty,
            params,
            view,
            frame: Mutex::new(None),
            timer: PassTimer::new(ctx),
            upload_ms,
        };
        r.set_transfer_function(tf);
        Ok(r)
    }

    /// Rebakes the LUT texture and the macro cells' empty flags.
    pub fn set_transfer_function(&mut self, tf: &TransferFunction) {
        let lut = self.settings.lut(tf);
        let texels: Vec<[f32; 4]> =
            lut.rgba.iter().copied().chain(lut.alpha_raw.iter().map(|&a| [a, 0.0, 0.0, 0.0])).collect();
        let n = lut.len() as u32;
        self.ctx.queue.write_texture(
            self.lut.as_image_copy(),
            bytemuck::cast_slice(&texels),
            wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(n * 16), rows_per_image: Some(2) },
            self.lut.size(),
        );
        if let Some(p) = &lut.pairs {
            let n = p.size as u32;
            let texels: Vec<[f32; 4]> =
                p.rgba.iter().copied().chain(p.at.iter().map(|&w| [w, 0.0, 0.0, 0.0])).collect();
            self.ctx.queue.write_texture(
                self.pairs.as_image_copy(),
                bytemuck::cast_slice(&texels),
                wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(n * 16), rows_per_image: Some(2 * n) },
                self.pairs.size(),
            );
        }
        if let Some(g) = &mut self.grid {
            g.classify(&lut);
            // 0, 1 (empty), or 2 (its coarse cell empty too), as `MacroGrid::empty` says.
            let flags: Vec<u32> = g.empty.iter().map(|&e| e as u32).collect();
            self.ctx.queue.write_buffer(&self.empty, 0, bytemuck::cast_slice(&flags));
        }
    }

    pub fn settings(&self) -> &RenderSettings {
        &self.settings
    }

    pub fn config(&self) -> &GpuConfig {
        &self.cfg
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// The volume texture's format, for reports.
    pub fn volume_format(&self) -> wgpu::TextureFormat {
        self.volume.format()
    }

    /// Share of macro cells the transfer function makes invisible.
    pub fn empty_fraction(&self) -> f64 {
        self.grid.as_ref().map_or(0.0, |g| g.empty_fraction())
    }

    pub fn render(&self, camera: &Camera) -> Result<RenderOutput, GpuRenderError> {
        self.render_with(camera, &self.settings)
    }

    /// Renders with other settings of the same transfer function and step; `lut_size` and
    /// `step_voxels` must match the ones baked in.
    pub fn render_with(&self, camera: &Camera, settings: &RenderSettings) -> Result<RenderOutput, GpuRenderError> {
        self.render_timed(camera, settings).map(|(out, _)| out)
    }

    pub fn render_timed(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
    ) -> Result<(RenderOutput, GpuTiming), GpuRenderError> {
        self.dispatch(camera, settings, Cut::None).map(|(out, timing, _)| (out, timing))
    }

    fn dispatch(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        cut: Cut,
    ) -> Result<(RenderOutput, GpuTiming, Vec<f64>), GpuRenderError> {
        let start = Instant::now();
        let vol = &*self.vol;
        let range = frame_depth_range(vol, camera);
        let mut frame = Frame25D::empty(camera, settings.depth_precision, range);
        let (w, h) = (frame.width, frame.height);
        let pixels = w as u64 * h as u64;
        let (layers, bins) = (cut.layers() as u64, cut.bins() as u64);
        let limits = self.ctx.device.limits();
        let (plane, staging) = (pixels * 4 * layers.max(1), staging_bytes(pixels, layers, bins));
        for (bytes, limit) in [(plane, limits.max_storage_buffer_binding_size), (staging, limits.max_buffer_size)] {
            if bytes > limit {
                return Err(GpuRenderError::FrameTooLarge { w, h, bytes, limit });
            }
        }
        let (params, view) = self.params(camera, &range, settings, cut, w, h);
        // One frame at a time: the lock covers the shared uniform buffer, from its write to the
        // read-back, so concurrent callers never see each other's constants.
        let mut slot = self.frame.lock().unwrap_or_else(|p| p.into_inner());
        self.ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
        self.ctx.queue.write_buffer(&self.view, 0, bytemuck::bytes_of(&view));
        if !slot.as_ref().is_some_and(|f| f.fits(pixels, layers, bins)) {
            let (p, l, b) = slot.as_ref().map_or((0, 0, 0), |f| (f.pixels, f.layers, f.bins));
            *slot = Some(self.frame_buffers(pixels.max(p), layers.max(l), bins.max(b)));
        }
        let fb = slot.as_ref().expect("made above");
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&fb.stats, 0, Some(16 + 8 * bins));
        if layers > 0 {
            // A layer misses the pixels whose ray has nothing in its slab.
            enc.clear_buffer(&fb.layer_color, 0, Some(pixels * 4 * layers));
            enc.clear_buffer(&fb.layer_depth, 0, Some(pixels * 4 * layers));
        }
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("raycast"),
                timestamp_writes: self.timer.as_ref().map(|t| t.compute_writes()),
            });
            pass.set_pipeline(&self.raycast.pipeline);
            pass.set_bind_group(0, &fb.bind, &[]);
            pass.dispatch_workgroups(w.div_ceil(WORKGROUP), h.div_ceil(WORKGROUP), 1);
        }
        if let Some(t) = &self.timer {
            t.resolve(&mut enc);
        }
        // Read back: stats and bins, color, depth, normals (deferred), the layers' planes.
        let n = pixels * 4;
        let deferred = settings.deferred();
        let stats_len = 16 + 8 * bins;
        let mut at = 0;
        let mut copy = |src: &wgpu::Buffer, len: u64| {
            enc.copy_buffer_to_buffer(src, 0, &fb.staging, at, len);
            at += len;
            at - len
        };
        let stats_at = copy(&fb.stats, stats_len);
        // The probe's frame is never looked at: only its bins come back.
        let image = !matches!(cut, Cut::Histogram(_));
        let color_at = image.then(|| copy(&fb.color, n));
        let depth_at = image.then(|| copy(&fb.depth, n));
        let normals_at = (image && deferred).then(|| copy(&fb.normals, n));
        let layers_at =
            if layers > 0 { (copy(&fb.layer_color, n * layers), copy(&fb.layer_depth, n * layers)) } else { (0, 0) };
        self.ctx.queue.submit([enc.finish()]);
        let raw = self.ctx.read_buffer(&fb.staging, at)?;
        let gpu_ms = match &self.timer {
            Some(t) => Some(t.read_ms(&self.ctx)?),
            None => None,
        };
        drop(slot);
        let part = |from: u64, len: u64| &raw[from as usize..(from + len) as usize];
        if let Some(at) = color_at {
            frame.color.copy_from_slice(part(at, n));
        }
        if let Some(at) = depth_at {
            let codes: &[u32] = bytemuck::cast_slice(part(at, n));
            match &mut frame.depth {
                DepthBuffer::U8(d) => d.iter_mut().zip(codes).for_each(|(d, &c)| *d = c as u8),
                DepthBuffer::U16(d) => d.iter_mut().zip(codes).for_each(|(d, &c)| *d = c as u16),
            }
        }
        let st: &[u32] = bytemuck::cast_slice(part(stats_at, stats_len));
        if let Some(at) = normals_at {
            let oct: &[u32] = bytemuck::cast_slice(part(at, n));
            let shading = settings.shading.unwrap_or_default();
            frame.normals = Some(reprojection::Normals { shading, oct: oct.to_vec() });
        }
        for l in 0..layers {
            let mut layer = Layer::new(settings.depth_precision, pixels as usize);
            layer.color.copy_from_slice(part(layers_at.0 + l * n, n));
            let codes: &[u32] = bytemuck::cast_slice(part(layers_at.1 + l * n, n));
            for (i, &c) in codes.iter().enumerate() {
                layer.front.set_code(i, (c & 0xffff) as u16);
                layer.back.set_code(i, (c >> 16) as u16);
            }
            frame.layers.push(layer);
        }
        let hist = st[4..].chunks_exact(2).map(|b| (b[0] as u64 | (b[1] as u64) << 32) as f64 / HIST_SCALE).collect();
        let stats = RenderStats {
            covered_pixels: st[0] as usize,
            hole_pixels: st[1] as usize,
            samples: st[2] as u64 | (st[3] as u64) << 32,
            ..Default::default()
        };
        let timing = GpuTiming { gpu_ms, wall_ms: start.elapsed().as_secs_f64() * 1e3 };
        Ok((RenderOutput { frame, stats, depth_choice: None, layer_choice: None }, timing, hist))
    }

    fn params(
        &self,
        camera: &Camera,
        range: &reprojection::DepthRange,
        s: &RenderSettings,
        cut: Cut,
        w: u32,
        h: u32,
    ) -> (Params, View) {
        let vol = &*self.vol;
        let f = FrameSetup::new(camera, range, s.depth_precision.steps() as f32);
        let (vscale, voff) = vol.voxel_transform();
        let e = vol.extent();
        let v4 = |a: [f32; 3], w: f32| [a[0], a[1], a[2], w];
        let heuristic = DepthHeuristic::ALL.iter().position(|&x| x == s.heuristic).unwrap_or(0) as u32;
        let flags = (s.interp == Interp::Trilinear) as u32
            | ((s.compositing == Compositing::Mip) as u32) << 1
            | (s.shading.is_some() as u32) << 2
            | (self.grid.is_some() as u32) << 3
            | (s.deferred() as u32) << 4
            | ((s.uses_pairs() && self.pairs.width() > 1) as u32) << 5
            | ((s.gradient == crate::raycast::Gradient::Smooth) as u32) << 6;
        let sh = s.shading.unwrap_or_default();
        let cells = self.grid.as_ref().map_or([1, 1, 1], |g| g.cells.map(|c| c as u32));
        let view = View {
            inv: f.inv.map(|c| c.to_array()),
            clip_z: f.clip_z.to_array(),
            clip_w: f.clip_w.to_array(),
            viewport: f.vp,
            depth: [f.range.0, f.range.1, f.steps, s.step(vol)],
            ..View::zeroed()
        };
        let view = match cut {
            Cut::None => view,
            Cut::Slabs { axis, bounds, layers } => {
                let mut b = [0f32; 8];
                b[..bounds.len()].copy_from_slice(bounds);
                View {
                    cut: [1, bounds.len() as u32, 0, layers as u32],
                    axis: axis.0,
                    bounds: [[b[0], b[1], b[2], b[3]], [b[4], b[5], b[6], b[7]]],
                    ..view
                }
            }
            Cut::Histogram(p) => {
                View { cut: [2, 0, p.bins as u32, 0], axis: p.axis.0, hist: [p.lo, p.hi, 0.0, 0.0], ..view }
            }
        };
        let params = Params {
            lo: v4(vol.box_min().as_vec3().to_array(), 0.0),
            hi: v4(vol.box_max().as_vec3().to_array(), 0.0),
            vscale: v4(vscale, 0.0),
            voff: v4(voff, 0.0),
            dims: v4(vol.dims.map(|d| d as f32), s.lut_size.max(2) as f32),
            voxel: v4(std::array::from_fn(|a| (e[a] / vol.dims[a] as f64) as f32), 0.0),
            shading: [sh.ambient, sh.diffuse, sh.specular, 0.0],
            thr: [s.threshold, s.relative_threshold, s.early_termination, HOLE_ALPHA],
            cfg: [w, h, heuristic, flags],
            grid: [cells[0], cells[1], cells[2], crate::grid::CELL as u32],
            extra: [sh.shininess, self.pairs.width(), crate::grid::COARSE as u32, 0],
        };
        (params, view)
    }

    fn frame_buffers(&self, pixels: u64, layers: u64, bins: u64) -> FrameBuffers {
        let device = &self.ctx.device;
        let buf = |label, size, usage| {
            device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage, mapped_at_creation: false })
        };
        let out = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST;
        let color = buf("frame color", pixels * 4, out);
        let depth = buf("frame depth codes", pixels * 4, out);
        let stats = buf("frame stats", 16 + 8 * bins, out);
        let normals = buf("frame normals", pixels * 4, out);
        // Bound even without layers: one word.
        let plane = (pixels * 4 * layers).max(4);
        let layer_color = buf("frame layer colors", plane, out);
        let layer_depth = buf("frame layer codes", plane, out);
        let staging = buf(
            "frame read-back",
            staging_bytes(pixels, layers, bins),
            wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        );
        let volume_view = self.volume.create_view(&Default::default());
        let lut_view = self.lut.create_view(&Default::default());
        let pairs_view = self.pairs.create_view(&Default::default());
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("raycast"),
            layout: &self.raycast.layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: self.params.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(&volume_view) },
                wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::Sampler(&self.sampler) },
                wgpu::BindGroupEntry { binding: 3, resource: wgpu::BindingResource::TextureView(&lut_view) },
                wgpu::BindGroupEntry { binding: 4, resource: self.empty.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 5, resource: color.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 6, resource: depth.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 7, resource: stats.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 8, resource: normals.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 9, resource: wgpu::BindingResource::TextureView(&pairs_view) },
                wgpu::BindGroupEntry { binding: 10, resource: self.view.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 11, resource: layer_color.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 12, resource: layer_depth.as_entire_binding() },
            ],
        });
        FrameBuffers { pixels, layers, bins, bind, color, depth, stats, normals, layer_color, layer_depth, staging }
    }
}

/// The read-back buffer's size: color, depth and normals, stats and bins, the layers' planes.
fn staging_bytes(pixels: u64, layers: u64, bins: u64) -> u64 {
    pixels * 12 + 16 + 8 * bins + 2 * pixels * 4 * layers
}

/// The volume as a 3D texture in the most precise format the adapter can filter.
fn upload_volume(ctx: &GpuContext, vol: &Volume) -> wgpu::Texture {
    let [w, h, d] = vol.dims.map(|x| x as u32);
    let (format, bytes, bpp): (_, Vec<u8>, u32) = match &vol.data {
        VoxelData::U8(v) => (wgpu::TextureFormat::R8Unorm, v.clone(), 1),
        _ => {
            let (scale, offset) = vol.normalization();
            let norm = |i: usize| match &vol.data {
                VoxelData::U16(v) => v[i] as f32 * scale + offset,
                VoxelData::F32(v) => v[i] * scale + offset,
                VoxelData::U8(v) => v[i] as f32 / 255.0,
            };
            if ctx.has(wgpu::Features::FLOAT32_FILTERABLE) {
                let v: Vec<f32> = (0..vol.voxel_count()).map(norm).collect();
                (wgpu::TextureFormat::R32Float, bytemuck::cast_slice(&v).to_vec(), 4)
            } else {
                let v: Vec<u16> = (0..vol.voxel_count()).map(|i| half::f16::from_f32(norm(i)).to_bits()).collect();
                (wgpu::TextureFormat::R16Float, bytemuck::cast_slice(&v).to_vec(), 2)
            }
        }
    };
    let tex = ctx.device.create_texture(&wgpu::TextureDescriptor {
        label: Some(&vol.name),
        size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: d },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D3,
        format,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    ctx.queue.write_texture(
        tex.as_image_copy(),
        &bytes,
        wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(w * bpp), rows_per_image: Some(h) },
        tex.size(),
    );
    tex
}

/// The kernel cuts a layered frame as the SIMD packets do (`cut_*` in `raycast.wgsl`).
impl crate::backend::LayerCaster for GpuRenderer {
    fn probe(&self, camera: &Camera, settings: &RenderSettings, p: ProbeBins) -> Result<Vec<f64>, BackendError> {
        let one = RenderSettings { layers: LayerCount::One, ..settings.clone() };
        let cut = Cut::Histogram(ProbeBins { bins: p.bins.max(1), ..p });
        self.dispatch(camera, &one, cut).map(|(.., hist)| hist).map_err(BackendError::from)
    }

    fn render_slabs(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        axis: DepthAxis,
        slabs: &Slabs,
    ) -> Result<RenderOutput, BackendError> {
        let cut = Cut::Slabs { axis, bounds: slabs.cut_bounds(), layers: settings.layers.max() };
        self.dispatch(camera, settings, cut).map(|(out, ..)| out).map_err(BackendError::from)
    }
}
