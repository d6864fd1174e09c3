//! The GPU reprojector: a wgpu render pipeline that draws a 2.5D frame as one point per source
//! pixel (and, for [`Method::Mesh`], a triangle mesh under the points) into a per-eye target.
//!
//! Per frame only the source textures change ([`GpuReprojector::upload`], thesis 6.2.1); per
//! eye and vsync only the warp matrix does ([`GpuReprojector::draw`]). Several sources (slots)
//! are drawn into one target with one depth test, slot 0 winning ties
//! ([`GpuReprojector::upload_slot`], as `Reprojector::reproject_all`); a source with normals is
//! lit per vertex for the target eye (deferred shading).

use super::{GpuContext, GpuError, PassTimer};
use crate::camera::Camera;
use crate::frame::{DepthBuffer, DepthPrecision, DepthRange, Frame25D};
use crate::reproject::{Image, Method};
use crate::warp::{unwarp, DiscontinuityTest, FartherBy, WarpChain};
use glam::DMat4;
use std::time::Instant;

/// Matches the CPU reprojector's `MAX_QUAD_PIXELS`.
const MAX_QUAD_PIXELS: f32 = 64.0;
const TARGET_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// Keep in sync with `Params` in reproject.wgsl, field by field.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    to_clip: [[f32; 4]; 4],
    /// Source (x_win, y_win, d, 1) → object space relative to the target eye.
    to_eye: [[f32; 4]; 4],
    src: [f32; 4],
    /// Target width, height, largest quad, z bias.
    tgt: [f32; 4],
    /// Ambient, diffuse, specular, shininess.
    light: [f32; 4],
    /// Source width, height, 1 when deferred, the least alpha (of 255) a point needs.
    size: [u32; 4],
    /// The depth tests: the mesh's discontinuity test (k0, k1), a fill frame's z scale (its
    /// offset is `tgt[3]`), 1 when the mesh keeps sloped quads (`slopes`), else 0.
    depth: [f32; 4],
}

/// Keep in sync with `CompositeParams` in composite.wgsl, field by field.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CompositeParams {
    background: [f32; 4],
    /// Layers drawn, 1 when the fill plane holds fill frames, and the fill plane's index.
    count: u32,
    fill: u32,
    fill_layer: u32,
    pad: u32,
}

struct Source {
    color: wgpu::Texture,
    depth: wgpu::Texture,
    /// Octahedral normal codes (R32Uint); 1×1 when the frame has none.
    normals: wgpu::Texture,
    shading: Option<crate::Shading>,
    precision: DepthPrecision,
    camera: Camera,
    range: DepthRange,
    width: u32,
    height: u32,
}

/// One eye's render target and, per source slot, its uniforms.
struct Target {
    color: wgpu::Texture,
    depth: wgpu::Texture,
    params: Vec<wgpu::Buffer>,
    bind: Vec<Option<wgpu::BindGroup>>,
    /// A layered frame's planes as two array textures (color, depth): one layer per frame
    /// layer, then the fill plane.
    planes: Option<(wgpu::Texture, wgpu::Texture)>,
    layer_params: Vec<wgpu::Buffer>,
    layer_bind: Vec<Option<wgpu::BindGroup>>,
    composite_params: Option<wgpu::Buffer>,
    composite_bind: Option<wgpu::BindGroup>,
}

/// Time of one [`GpuReprojector::reproject_timed`] call.
#[derive(Clone, Copy, Debug, Default)]
pub struct ReprojectTiming {
    /// The render pass on the GPU, from timestamp queries (`None` without them).
    pub gpu_ms: Option<f64>,
    /// Encode, submit and wait, on the CPU clock.
    pub wall_ms: f64,
}

pub struct GpuReprojector {
    ctx: GpuContext,
    format: wgpu::TextureFormat,
    /// Background color of holes (premultiplied RGBA8).
    pub background: [u8; 4],
    /// Largest relative jump in source eye distance a mesh triangle may span, as the CPU
    /// reprojector's ([`DiscontinuityTest`]).
    pub discontinuity: f32,
    /// Keep quads that continue their neighbours' slope, as the CPU reprojector's
    /// [`crate::reproject::Reprojector::slopes`] (off by default, as there).
    pub slopes: bool,
    layout: wgpu::BindGroupLayout,
    points: wgpu::RenderPipeline,
    mesh: wgpu::RenderPipeline,
    /// The same into a layered frame's planes (`Rgba8Unorm`, as the CPU stores layers).
    plane_points: wgpu::RenderPipeline,
    plane_mesh: wgpu::RenderPipeline,
    composite_layout: wgpu::BindGroupLayout,
    composite: wgpu::RenderPipeline,
    sources: Vec<Option<Source>>,
    /// Slot 0's layers as sources of their own (color, and each segment's middle as a 16-bit
    /// depth code); the first `layered` are drawn, none for a one-layer frame.
    layers: Vec<Option<Source>>,
    layered: usize,
    /// Slots drawn: the first `active` of `sources`.
    active: usize,
    targets: Vec<Target>,
    timer: Option<PassTimer>,
}

impl GpuReprojector {
    /// Draws into `Rgba8Unorm` targets.
    pub fn new(ctx: &GpuContext) -> Self {
        Self::with_format(ctx, TARGET_FORMAT)
    }

    /// Draws into targets of `format` (an XR runtime's swapchain format, say). An sRGB format
    /// encodes on write: the frames' colors are taken as linear then.
    pub fn with_format(ctx: &GpuContext, format: wgpu::TextureFormat) -> Self {
        let device = &ctx.device;
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("reproject.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("reproject.wgsl").into()),
        });
        let tex = |binding, sample_type| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::VERTEX,
            ty: wgpu::BindingType::Texture {
                sample_type,
                view_dimension: wgpu::TextureViewDimension::D2,
                multisampled: false,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("reproject"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage { read_only: true },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                tex(1, wgpu::TextureSampleType::Float { filterable: false }),
                tex(2, wgpu::TextureSampleType::Uint),
                tex(3, wgpu::TextureSampleType::Uint),
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("reproject"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = |entry: &str, topology, format: wgpu::TextureFormat| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(entry),
                layout: Some(&pl),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    buffers: &[],
                },
                primitive: wgpu::PrimitiveState { topology, cull_mode: None, ..Default::default() },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some("fs"),
                    compilation_options: Default::default(),
                    targets: &[Some(format.into())],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let composite_layout = composite_layout(device);
        Self {
            ctx: ctx.clone(),
            format,
            background: [0; 4],
            discontinuity: 0.04,
            slopes: false,
            points: pipeline("vs_points", wgpu::PrimitiveTopology::PointList, format),
            mesh: pipeline("vs_mesh", wgpu::PrimitiveTopology::TriangleList, format),
            plane_points: pipeline("vs_points", wgpu::PrimitiveTopology::PointList, TARGET_FORMAT),
            plane_mesh: pipeline("vs_mesh", wgpu::PrimitiveTopology::TriangleList, TARGET_FORMAT),
            composite: composite_pipeline(device, &composite_layout, format),
            composite_layout,
            layout,
            sources: Vec::new(),
            layers: Vec::new(),
            layered: 0,
            active: 1,
            targets: Vec::new(),
            timer: PassTimer::new(ctx),
        }
    }

    /// Uploads a new frame into slot 0 and draws only it.
    pub fn upload(&mut self, frame: &Frame25D) {
        self.upload_slot(0, frame);
        self.active = 1;
    }

    /// Draws the first `n` slots (those uploaded), slot 0 winning depth ties.
    pub fn set_active(&mut self, n: usize) {
        self.active = n.clamp(1, self.sources.len().max(1));
    }

    /// Uploads a frame into source slot `slot` with `queue.write_texture`; textures are made
    /// again only when the frame's size, depth precision or normals change. A layered frame in
    /// slot 0 uploads each layer as a source of its own too.
    pub fn upload_slot(&mut self, slot: usize, frame: &Frame25D) {
        while self.sources.len() <= slot {
            self.sources.push(None);
        }
        let normals = frame.normals.as_ref().filter(|n| n.oct.len() == frame.pixel_count());
        if put(&self.ctx, &mut self.sources[slot], frame, &frame.color, &frame.depth, normals) {
            for t in &mut self.targets {
                if let Some(b) = t.bind.get_mut(slot) {
                    *b = None;
                }
            }
        }
        if slot != 0 {
            return;
        }
        self.layered = frame.layers.len().min(crate::frame::MAX_LAYERS);
        let mid = crate::frame::SegmentMid::of(frame);
        let p16 = DepthPrecision::Bits16;
        for (l, layer) in frame.layers.iter().take(self.layered).enumerate() {
            let mut codes = DepthBuffer::new(p16, frame.pixel_count());
            for i in 0..frame.pixel_count() {
                let f = layer.front.code(i);
                if f != 0 {
                    codes.set_code(i, p16.quantize(mid.d(f, layer.back.code(i)) as f64));
                }
            }
            while self.layers.len() <= l {
                self.layers.push(None);
            }
            if put(&self.ctx, &mut self.layers[l], frame, &layer.color, &codes, normals) {
                for t in &mut self.targets {
                    if let Some(b) = t.layer_bind.get_mut(l) {
                        *b = None;
                    }
                }
            }
        }
    }

    fn target(&mut self, eye: usize, w: u32, h: u32) -> &mut Target {
        while self.targets.len() <= eye {
            let (color, depth) = self.attachments(1, 1);
            self.targets.push(Target {
                color,
                depth,
                params: Vec::new(),
                bind: Vec::new(),
                planes: None,
                layer_params: Vec::new(),
                layer_bind: Vec::new(),
                composite_params: None,
                composite_bind: None,
            });
        }
        while self.targets[eye].params.len() < self.sources.len().max(1) {
            let params = self.params_buffer();
            let t = &mut self.targets[eye];
            t.params.push(params);
            t.bind.push(None);
        }
        if self.targets[eye].color.width() != w || self.targets[eye].color.height() != h {
            let (color, depth) = self.attachments(w, h);
            let t = &mut self.targets[eye];
            (t.color, t.depth) = (color, depth);
            (t.planes, t.composite_bind) = (None, None);
        }
        &mut self.targets[eye]
    }

    /// A layered frame's planes for eye slot `eye`, `w` × `h`: one per layer and the fill plane.
    fn planes(&mut self, eye: usize, w: u32, h: u32) {
        let n = (crate::frame::MAX_LAYERS + 1) as u32;
        if self.targets[eye].planes.is_none() {
            let make = |label, format| {
                self.ctx.device.create_texture(&wgpu::TextureDescriptor {
                    label: Some(label),
                    size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: n },
                    mip_level_count: 1,
                    sample_count: 1,
                    dimension: wgpu::TextureDimension::D2,
                    format,
                    usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
                    view_formats: &[],
                })
            };
            let planes = (make("layer planes color", TARGET_FORMAT), make("layer planes depth", DEPTH_FORMAT));
            let t = &mut self.targets[eye];
            (t.planes, t.composite_bind) = (Some(planes), None);
        }
        while self.targets[eye].layer_params.len() < crate::frame::MAX_LAYERS {
            let b = self.params_buffer();
            let t = &mut self.targets[eye];
            t.layer_params.push(b);
            t.layer_bind.push(None);
        }
        if self.targets[eye].composite_params.is_none() {
            let b = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("composite params"),
                size: std::mem::size_of::<CompositeParams>() as u64,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.targets[eye].composite_params = Some(b);
        }
        if self.targets[eye].composite_bind.is_none() {
            let t = &self.targets[eye];
            let (color, depth) = t.planes.as_ref().expect("made above");
            let array = |tex: &wgpu::Texture| {
                tex.create_view(&wgpu::TextureViewDescriptor {
                    dimension: Some(wgpu::TextureViewDimension::D2Array),
                    ..Default::default()
                })
            };
            let (c, d) = (array(color), array(depth));
            let params = t.composite_params.as_ref().expect("made above");
            let bind = self.ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("composite"),
                layout: &self.composite_layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: params.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(&c) },
                    wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::TextureView(&d) },
                ],
            });
            self.targets[eye].composite_bind = Some(bind);
        }
    }

    fn params_buffer(&self) -> wgpu::Buffer {
        self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("reproject params"),
            size: std::mem::size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    fn attachments(&self, w: u32, h: u32) -> (wgpu::Texture, wgpu::Texture) {
        let make = |label, format, usage| self.ctx.texture_2d(label, (w, h), format, usage);
        let u = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
        (
            make("reprojected color", self.format, u | wgpu::TextureUsages::TEXTURE_BINDING),
            make("reprojected depth", DEPTH_FORMAT, u),
        )
    }

    /// Records the warp of the uploaded frame into eye slot `eye`'s own target, sized to
    /// `target`'s viewport. Nothing is drawn before the first upload.
    pub fn draw(&mut self, enc: &mut wgpu::CommandEncoder, eye: usize, target: &Camera, method: Method) {
        let (w, h) = (target.viewport.width(), target.viewport.height());
        let color = self.target(eye, w, h).color.create_view(&Default::default());
        self.draw_into(enc, eye, &color, None, target, method, false);
    }

    /// Records the warp into a color view the caller owns (a swapchain image, a window's
    /// texture), of this reprojector's format and sized to `target`'s viewport. The depth goes
    /// to `depth` ([`Self::DEPTH_FORMAT`], same size) where given, else to eye slot `eye`'s own.
    #[allow(clippy::too_many_arguments)]
    pub fn draw_into(
        &mut self,
        enc: &mut wgpu::CommandEncoder,
        eye: usize,
        color: &wgpu::TextureView,
        depth: Option<&wgpu::TextureView>,
        target: &Camera,
        method: Method,
        timed: bool,
    ) {
        let (w, h) = (target.viewport.width().max(1), target.viewport.height().max(1));
        let own_depth = self.target(eye, w, h).depth.create_view(&Default::default());
        let depth = depth.unwrap_or(&own_depth);
        self.prepare_slots(eye, target);
        if self.layered > 0 {
            return self.draw_layered(enc, eye, color, depth, target, method, timed);
        }
        let timer = self.timer.as_ref().filter(|_| timed);
        // Without a frame the pass still clears the target: holes everywhere.
        let mut pass = begin(enc, color, depth, self.background, timer.map(|t| t.render_writes()));
        for slot in 0..self.active {
            let (Some(Some(src)), Some(Some(bind))) = (self.sources.get(slot), self.targets[eye].bind.get(slot)) else {
                continue;
            };
            // A fill slot with the mesh draws triangles only, as the CPU reprojector does.
            draw_source(&mut pass, (&self.points, &self.mesh), src, bind, target, method, slot == 0);
        }
    }

    /// Writes each drawn slot's uniforms for `target`, and makes its bind group where missing.
    fn prepare_slots(&mut self, eye: usize, target: &Camera) {
        for slot in 0..self.active.min(self.sources.len()) {
            let Some(src) = &self.sources[slot] else { continue };
            let p = self.params(src, target, slot > 0);
            let t = &self.targets[eye];
            self.ctx.queue.write_buffer(&t.params[slot], 0, bytemuck::bytes_of(&p));
            if t.bind[slot].is_none() {
                let bind = self.bind(&t.params[slot], src);
                self.targets[eye].bind[slot] = Some(bind);
            }
        }
    }

    /// A layered frame: each layer into its own plane with its own depth test, older frames into
    /// the fill plane, then one full-screen pass composites the planes per pixel by depth (as
    /// `Reprojector::reproject_layered`).
    #[allow(clippy::too_many_arguments)]
    fn draw_layered(
        &mut self,
        enc: &mut wgpu::CommandEncoder,
        eye: usize,
        color: &wgpu::TextureView,
        depth: &wgpu::TextureView,
        target: &Camera,
        method: Method,
        timed: bool,
    ) {
        let (w, h) = (target.viewport.width().max(1), target.viewport.height().max(1));
        self.planes(eye, w, h);
        for l in 0..self.layered {
            let Some(src) = &self.layers[l] else { continue };
            let p = self.params(src, target, false);
            let t = &self.targets[eye];
            self.ctx.queue.write_buffer(&t.layer_params[l], 0, bytemuck::bytes_of(&p));
            if t.layer_bind[l].is_none() {
                let bind = self.bind(&t.layer_params[l], src);
                self.targets[eye].layer_bind[l] = Some(bind);
            }
        }
        let timer = self.timer.as_ref().filter(|_| timed);
        let t = &self.targets[eye];
        let (colors, depths) = t.planes.as_ref().expect("made by planes()");
        // One layer of each plane array, as an attachment.
        let view = |tex: &wgpu::Texture, layer: usize| {
            tex.create_view(&wgpu::TextureViewDescriptor {
                dimension: Some(wgpu::TextureViewDimension::D2),
                base_array_layer: layer as u32,
                array_layer_count: Some(1),
                ..Default::default()
            })
        };
        let pipelines = (&self.plane_points, &self.plane_mesh);
        for l in 0..self.layered {
            let (c, d) = (view(colors, l), view(depths, l));
            // The GPU time spans every pass: it starts with the first layer's.
            let writes = timer
                .filter(|_| l == 0)
                .map(|t| wgpu::RenderPassTimestampWrites { end_of_pass_write_index: None, ..t.render_writes() });
            let mut pass = begin(enc, &c, &d, [0; 4], writes);
            if let (Some(src), Some(Some(bind))) = (&self.layers[l], t.layer_bind.get(l)) {
                draw_source(&mut pass, pipelines, src, bind, target, method, true);
            }
        }
        let fill = self.active > 1;
        if fill {
            let n = crate::frame::MAX_LAYERS;
            let (c, d) = (view(colors, n), view(depths, n));
            let mut pass = begin(enc, &c, &d, [0; 4], None);
            for slot in 1..self.active {
                let (Some(src), Some(Some(bind))) = (&self.sources[slot], t.bind.get(slot)) else { continue };
                draw_source(&mut pass, pipelines, src, bind, target, method, false);
            }
        }
        let cp = CompositeParams {
            background: self.background.map(|c| c as f32 / 255.0),
            count: self.layered as u32,
            fill: fill as u32,
            fill_layer: crate::frame::MAX_LAYERS as u32,
            pad: 0,
        };
        let params = t.composite_params.as_ref().expect("made by planes()");
        self.ctx.queue.write_buffer(params, 0, bytemuck::bytes_of(&cp));
        let writes =
            timer.map(|t| wgpu::RenderPassTimestampWrites { beginning_of_pass_write_index: None, ..t.render_writes() });
        let mut pass = begin(enc, color, depth, self.background, writes);
        pass.set_pipeline(&self.composite);
        pass.set_bind_group(0, t.composite_bind.as_ref().expect("made by planes()"), &[]);
        pass.draw(0..3, 0..1);
    }

    /// A source's uniforms for `target`; a `fill` source yields ties to slot 0.
    fn params(&self, src: &Source, target: &Camera, fill: bool) -> Params {
        let (w, h) = (target.viewport.width().max(1), target.viewport.height().max(1));
        let chain = WarpChain::between(&src.camera, &src.range, target);
        let to_eye = DMat4::from_translation(-target.eye_position())
            * unwarp(&src.camera.view, &src.camera.proj, &src.camera.viewport, &src.range);
        let sh = src.shading.unwrap_or_default();
        // Slots after the first fill holes, as the CPU reprojector's fill frames.
        let farther = if fill { FartherBy::new(target, crate::reproject::FILL_FARTHER) } else { FartherBy::NONE };
        let min_alpha = if fill { crate::reproject::FILL_MIN_ALPHA as u32 } else { 0 };
        let disc = DiscontinuityTest::for_target(&src.camera, &src.range, target, self.discontinuity);
        Params {
            to_clip: chain.clip_matrix().0.to_cols_array_2d(),
            to_eye: to_eye.as_mat4().to_cols_array_2d(),
            src: [
                src.camera.viewport.l as f32,
                (src.camera.viewport.b + src.camera.viewport.h) as f32,
                (1.0 / src.precision.steps()) as f32,
                // A finer source's point reach (under 1) in place of its footprint (then 1).
                match crate::warp::point_reach(&src.camera, target) {
                    r if r < 1.0 => r,
                    _ => crate::warp::point_footprint(&src.camera, target) as f32,
                },
            ],
            tgt: [w as f32, h as f32, MAX_QUAD_PIXELS, farther.offset],
            light: [sh.ambient, sh.diffuse, sh.specular, sh.shininess as f32],
            size: [src.width, src.height, src.shading.is_some() as u32, min_alpha],
            depth: [disc.k0, disc.k1, farther.scale, self.slopes as u32 as f32],
        }
    }

    fn bind(&self, params: &wgpu::Buffer, src: &Source) -> wgpu::BindGroup {
        let view = |tex: &wgpu::Texture| tex.create_view(&Default::default());
        let (c, d, n) = (view(&src.color), view(&src.depth), view(&src.normals));
        self.ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("reproject"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: params.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(&c) },
                wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::TextureView(&d) },
                wgpu::BindGroupEntry { binding: 3, resource: wgpu::BindingResource::TextureView(&n) },
            ],
        })
    }

    pub const TARGET_FORMAT: wgpu::TextureFormat = TARGET_FORMAT;
    pub const DEPTH_FORMAT: wgpu::TextureFormat = DEPTH_FORMAT;

    /// Eye slot `eye`'s color target after [`Self::draw`], for sampling or presenting.
    pub fn target_texture(&self, eye: usize) -> Option<&wgpu::Texture> {
        self.targets.get(eye).map(|t| &t.color)
    }

    /// Draws, submits, waits and reports the time, with the GPU pass time where the device has
    /// timestamp queries.
    pub fn reproject_timed(&mut self, target: &Camera, method: Method) -> Result<ReprojectTiming, GpuError> {
        let t0 = Instant::now();
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        let (w, h) = (target.viewport.width(), target.viewport.height());
        let color = self.target(0, w, h).color.create_view(&Default::default());
        self.draw_into(&mut enc, 0, &color, None, target, method, true);
        if let Some(t) = &self.timer {
            t.resolve(&mut enc);
        }
        self.ctx.queue.submit([enc.finish()]);
        self.ctx.wait()?;
        let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
        let gpu_ms = match &self.timer {
            Some(t) => Some(t.read_ms(&self.ctx)?),
            None => None,
        };
        Ok(ReprojectTiming { gpu_ms, wall_ms })
    }

    /// Warps the uploaded frame into `target` and reads the image back (for tests and
    /// evaluation; the display path samples [`Self::target_texture`] instead).
    pub fn reproject(&mut self, target: &Camera, method: Method) -> Result<Image, GpuError> {
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.draw(&mut enc, 0, target, method);
        self.ctx.queue.submit([enc.finish()]);
        let t = &self.targets[0];
        let color = self.ctx.read_texture(&t.color, wgpu::TextureAspect::All, 4)?;
        let raw = self.ctx.read_texture(&t.depth, wgpu::TextureAspect::DepthOnly, 4)?;
        let depth: Vec<f32> = bytemuck::cast_slice::<u8, f32>(&raw).to_vec();
        // Nothing drawn keeps the cleared depth of 1.0 (points at exactly z = 1 fail `Less`).
        let hole: Vec<bool> = depth.iter().map(|&z| z >= 1.0).collect();
        let depth = depth.iter().zip(&hole).map(|(&z, &h)| if h { f32::INFINITY } else { z }).collect();
        Ok(Image { width: t.color.width(), height: t.color.height(), color, depth, hole })
    }
}

/// A render pass into `color` and `depth`, both cleared (depth to 1: nothing drawn).
fn begin<'e>(
    enc: &'e mut wgpu::CommandEncoder,
    color: &wgpu::TextureView,
    depth: &wgpu::TextureView,
    clear: [u8; 4],
    timestamp_writes: Option<wgpu::RenderPassTimestampWrites<'_>>,
) -> wgpu::RenderPass<'e> {
    let [r, g, b, a] = clear.map(|c| c as f64 / 255.0);
    enc.begin_render_pass(&wgpu::RenderPassDescriptor {
        label: Some("reproject"),
        color_attachments: &[Some(wgpu::RenderPassColorAttachment {
            view: color,
            depth_slice: None,
            resolve_target: None,
            ops: wgpu::Operations {
                load: wgpu::LoadOp::Clear(wgpu::Color { r, g, b, a }),
                store: wgpu::StoreOp::Store,
            },
        })],
        depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
            view: depth,
            depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Store }),
            stencil_ops: None,
        }),
        timestamp_writes,
        occlusion_query_set: None,
        multiview_mask: None,
    })
}

/// Draws one source: points (unless a fill source under the mesh) and the mesh.
fn draw_source(
    pass: &mut wgpu::RenderPass<'_>,
    (points, mesh): (&wgpu::RenderPipeline, &wgpu::RenderPipeline),
    src: &Source,
    bind: &wgpu::BindGroup,
    target: &Camera,
    method: Method,
    first: bool,
) {
    pass.set_bind_group(0, bind, &[]);
    let with_mesh = method == Method::Mesh && src.width > 1 && src.height > 1;
    if first || !with_mesh {
        pass.set_pipeline(points);
        // One instance per pixel of a coarse source's footprint (`vs_points`).
        let k = crate::warp::point_footprint(&src.camera, target);
        pass.draw(0..src.width * src.height, 0..k * k);
    }
    if with_mesh {
        pass.set_pipeline(mesh);
        pass.draw(0..6 * (src.width - 1) * (src.height - 1), 0..1);
    }
}

/// Uploads color, depth codes and normals into a source slot, made again when the size, the
/// precision or the normals change; returns whether it was (its bind groups are stale then).
fn put(
    ctx: &GpuContext,
    slot: &mut Option<Source>,
    frame: &Frame25D,
    color: &[u8],
    depth: &DepthBuffer,
    normals: Option<&crate::Normals>,
) -> bool {
    let (w, h) = (frame.width, frame.height);
    let precision = depth.precision();
    let lit = frame.normals.is_some();
    let fits = slot
        .as_ref()
        .is_some_and(|s| s.width == w && s.height == h && s.precision == precision && s.shading.is_some() == lit);
    if !fits {
        let make = |label, size, format| {
            let usage = wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST;
            ctx.texture_2d(label, size, format, usage)
        };
        let depth_format = match precision {
            DepthPrecision::Bits8 => wgpu::TextureFormat::R8Uint,
            DepthPrecision::Bits16 => wgpu::TextureFormat::R16Uint,
        };
        *slot = Some(Source {
            color: make("source color", (w, h), wgpu::TextureFormat::Rgba8Unorm),
            depth: make("source depth", (w, h), depth_format),
            normals: make("source normals", if lit { (w, h) } else { (1, 1) }, wgpu::TextureFormat::R32Uint),
            shading: None,
            precision,
            camera: frame.camera(),
            range: frame.depth_range,
            width: w,
            height: h,
        });
    }
    let src = slot.as_mut().expect("made above");
    src.camera = frame.camera();
    src.range = frame.depth_range;
    src.shading = frame.normals.as_ref().map(|n| n.shading);
    let write = |tex: &wgpu::Texture, data: &[u8], bpp: u32| {
        ctx.queue.write_texture(
            tex.as_image_copy(),
            data,
            wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(w * bpp), rows_per_image: Some(h) },
            tex.size(),
        )
    };
    write(&src.color, color, 4);
    match depth {
        DepthBuffer::U8(d) => write(&src.depth, d, 1),
        DepthBuffer::U16(d) => write(&src.depth, bytemuck::cast_slice(d), 2),
    }
    if let Some(n) = normals {
        write(&src.normals, bytemuck::cast_slice(&n.oct), 4);
    }
    !fits
}

fn composite_layout(device: &wgpu::Device) -> wgpu::BindGroupLayout {
    let array = |binding, sample_type| wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::FRAGMENT,
        ty: wgpu::BindingType::Texture {
            sample_type,
            view_dimension: wgpu::TextureViewDimension::D2Array,
            multisampled: false,
        },
        count: None,
    };
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("composite"),
        entries: &[
            wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: true },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            },
            array(1, wgpu::TextureSampleType::Float { filterable: false }),
            array(2, wgpu::TextureSampleType::Depth),
        ],
    })
}

fn composite_pipeline(
    device: &wgpu::Device,
    layout: &wgpu::BindGroupLayout,
    format: wgpu::TextureFormat,
) -> wgpu::RenderPipeline {
    let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("composite.wgsl"),
        source: wgpu::ShaderSource::Wgsl(include_str!("composite.wgsl").into()),
    });
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("composite"),
        bind_group_layouts: &[Some(layout)],
        immediate_size: 0,
    });
    device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some("composite"),
        layout: Some(&pl),
        vertex: wgpu::VertexState {
            module: &shader,
            entry_point: Some("vs_full"),
            compilation_options: Default::default(),
            buffers: &[],
        },
        primitive: Default::default(),
        depth_stencil: Some(wgpu::DepthStencilState {
            format: DEPTH_FORMAT,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Always),
            stencil: Default::default(),
            bias: Default::default(),
        }),
        multisample: Default::default(),
        fragment: Some(wgpu::FragmentState {
            module: &shader,
            entry_point: Some("fs_composite"),
            compilation_options: Default::default(),
            targets: &[Some(format.into())],
        }),
        multiview_mask: None,
        cache: None,
    })
}

#[cfg(test)]
mod tests {
    /// composite.wgsl sizes its arrays by its own constant: it must be the frame's cap.
    #[test]
    fn the_composite_shader_knows_the_layer_cap() {
        let want = format!("const MAX: u32 = {}u;", crate::frame::MAX_LAYERS);
        assert!(include_str!("composite.wgsl").contains(&want), "composite.wgsl lacks {want}");
    }
}
