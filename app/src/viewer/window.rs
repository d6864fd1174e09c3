//! The desktop window: winit + a wgpu surface with Fifo presentation. Every redraw it takes the
//! newest 2.5D frame from the slot and reprojects it to the current orbit camera: on the GPU
//! (only the frame's two textures change when a new one arrives), or on the CPU with the image
//! uploaded by `queue.write_texture` — the CPU is faster on a software adapter such as lavapipe.
//! It draws the image as a full-screen triangle and the egui HUD on top. Powerwall stereo
//! reprojects on the CPU.
//!
//! Mouse: left drag orbits, right drag pans, wheel zooms. Keys: H depth heuristic, M
//! reprojection method, T transfer function, L simulated latency, R toggles reprojection,
//! Escape quits.

use anyhow::{anyhow, Context, Result};
use glam::{DMat4, DVec3};
use net::client::Client;
use net::link::LinkParams;
use reprojection::gpu::{GpuContext, GpuReprojector};
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, DepthHeuristic, Viewport};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use winit::application::ApplicationHandler;
use winit::event::{ElementState, MouseButton, MouseScrollDelta, WindowEvent};
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::keyboard::{Key, NamedKey};
use winit::window::{Window, WindowId};

/// Where the window reprojects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ReprojectOn {
    /// The GPU, unless the adapter is a software one (lavapipe): then the CPU.
    Auto,
    Cpu,
    Gpu,
}

pub struct WindowOptions {
    pub size: (u32, u32),
    pub reproject_on: ReprojectOn,
    pub radius: f64,
    pub heuristic: DepthHeuristic,
    pub method: Method,
    pub tfs: Vec<String>,
    pub latency_ms: f64,
    pub jitter: f64,
    /// Close after this long (tests, scripted runs).
    pub seconds: Option<f64>,
}

const LATENCIES: [f64; 6] = [0.0, 50.0, 100.0, 200.0, 300.0, 500.0];

/// Whether a window can be opened here at all.
pub fn display_available() -> bool {
    std::env::var_os("DISPLAY").is_some() || std::env::var_os("WAYLAND_DISPLAY").is_some()
}

/// Powerwall stereo in the window: the wall, the head source and one client per server.
pub struct Stereo<'a> {
    pub wall: &'a super::powerwall::Wall,
    pub head: &'a super::powerwall::Head,
    pub clients: &'a [&'a Client],
}

/// Runs the window until it is closed (or `seconds` pass). Errors say why no window could open.
pub fn run(client: &Client, opts: WindowOptions) -> Result<()> {
    run_with(client, opts, None)
}

/// The window, mono (orbit camera) or, with `stereo`, head-tracked powerwall output.
pub fn run_with(client: &Client, opts: WindowOptions, stereo: Option<Stereo<'_>>) -> Result<()> {
    let event_loop = EventLoop::new().map_err(|e| anyhow!("cannot open a window: {e}"))?;
    event_loop.set_control_flow(ControlFlow::Poll);
    let mut app = App {
        client,
        opts,
        gfx: None,
        error: None,
        orbit: Orbit { yaw: 30.0, pitch: 15.0, distance: 1.0, pan: (0.0, 0.0) },
        drag: None,
        cursor: (0.0, 0.0),
        reprojector: Reprojector::new(),
        reprojector_right: Reprojector::new(),
        packed: Vec::new(),
        stereo,
        reproject: true,
        tf_index: 0,
        latency_index: 0,
        start: Instant::now(),
        frames: 0,
        fps: Rate::default(),
        server: Rate::default(),
        holes: 0.0,
        age_ms: 0.0,
    };
    app.latency_index = LATENCIES.iter().position(|&l| l == app.opts.latency_ms).unwrap_or(2);
    event_loop.run_app(&mut app).map_err(|e| anyhow!("window event loop: {e}"))?;
    match app.error.take() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

struct Orbit {
    yaw: f64,
    pitch: f64,
    distance: f64,
    pan: (f64, f64),
}

impl Orbit {
    fn camera(&self, radius: f64, vp: Viewport) -> Camera {
        let mut c = Camera::orbit(radius, self.yaw, self.pitch, 0.0, self.distance, 45.0, vp);
        c.view = DMat4::from_translation(DVec3::new(self.pan.0, self.pan.1, 0.0)) * c.view;
        c
    }
}

/// Events per second over the last second.
#[derive(Default)]
struct Rate {
    since: Option<Instant>,
    count: u64,
    last: u64,
    value: f64,
}

impl Rate {
    fn update(&mut self, total: u64) -> f64 {
        let now = Instant::now();
        let since = *self.since.get_or_insert(now);
        let dt = (now - since).as_secs_f64();
        if dt >= 1.0 {
            self.value = (total - self.last) as f64 / dt;
            self.last = total;
            self.since = Some(now);
        }
        self.count = total;
        self.value
    }
}

struct Gfx {
    window: Arc<Window>,
    surface: wgpu::Surface<'static>,
    device: wgpu::Device,
    queue: wgpu::Queue,
    config: wgpu::SurfaceConfiguration,
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    image: Option<(wgpu::Texture, wgpu::BindGroup, u32, u32)>,
    image_format: wgpu::TextureFormat,
    gpu: Option<GpuWarp>,
    /// Whether the last image came from the GPU reprojector.
    show_gpu: bool,
    egui_ctx: egui::Context,
    egui_state: egui_winit::State,
    egui_renderer: egui_wgpu::Renderer,
}

const BLIT: &str = r#"
@group(0) @binding(0) var image: texture_2d<f32>;
@group(0) @binding(1) var samp: sampler;
struct VsOut { @builtin(position) pos: vec4f, @location(0) uv: vec2f };
@vertex fn vs(@builtin(vertex_index) i: u32) -> VsOut {
    let uv = vec2f(f32((i << 1u) & 2u), f32(i & 2u));
    var o: VsOut;
    o.pos = vec4f(uv * 2.0 - 1.0, 0.0, 1.0);
    o.uv = vec2f(uv.x, 1.0 - uv.y);
    return o;
}
@fragment fn fs(v: VsOut) -> @location(0) vec4f { return textureSample(image, samp, v.uv); }
"#;

/// The GPU reprojector and the blit's binding of its target.
struct GpuWarp {
    rp: GpuReprojector,
    shown_ts: Option<u64>,
    bind: Option<(wgpu::BindGroup, u32, u32)>,
}

impl Gfx {
    fn new(window: Arc<Window>, on: ReprojectOn) -> Result<Self> {
        let instance = wgpu::Instance::default();
        let surface = instance.create_surface(window.clone()).context("creating a wgpu surface")?;
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            compatible_surface: Some(&surface),
            ..Default::default()
        }))
        .context("no wgpu adapter can present to this window")?;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("voxwarp display"),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .context("creating a wgpu device")?;
        let size = window.inner_size();
        let caps = surface.get_capabilities(&adapter);
        // egui blends in gamma space: prefer a plain (non-sRGB) surface format.
        let format = caps
            .formats
            .iter()
            .copied()
            .find(|f| !f.is_srgb())
            .or_else(|| caps.formats.first().copied())
            .ok_or_else(|| anyhow!("the surface offers no format"))?;
        let present_mode = if caps.present_modes.contains(&wgpu::PresentMode::Fifo) {
            wgpu::PresentMode::Fifo
        } else {
            caps.present_modes[0]
        };
        let config = wgpu::SurfaceConfiguration {
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            format,
            color_space: wgpu::SurfaceColorSpace::Auto,
            width: size.width.max(1),
            height: size.height.max(1),
            present_mode,
            alpha_mode: caps.alpha_modes[0],
            view_formats: vec![],
            desired_maximum_frame_latency: 2,
        };
        surface.configure(&device, &config);
        tracing::info!(
            "window: {} on {:?}, {format:?}, {present_mode:?}",
            adapter.get_info().name,
            adapter.get_info().backend
        );
        // Frame colors are display values: sampled through an sRGB view into an sRGB target
        // (or plain into a plain one) they come out unchanged.
        let image_format =
            if format.is_srgb() { wgpu::TextureFormat::Rgba8UnormSrgb } else { wgpu::TextureFormat::Rgba8Unorm };
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("blit"),
            source: wgpu::ShaderSource::Wgsl(BLIT.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("blit"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("blit"),
            bind_group_layouts: &[Some(&layout)],
            ..Default::default()
        });
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("blit"),
            layout: Some(&pl),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs"),
                buffers: &[],
                compilation_options: Default::default(),
            },
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs"),
                targets: &[Some(format.into())],
                compilation_options: Default::default(),
            }),
            primitive: Default::default(),
            depth_stencil: None,
            multisample: Default::default(),
            multiview_mask: None,
            cache: None,
        });
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let egui_ctx = egui::Context::default();
        // egui's bundled fonts are not in this registry: use the system's.
        if let Some(bytes) = crate::plot::system_font() {
            let mut fonts = egui::FontDefinitions::default();
            fonts.font_data.insert("system".into(), Arc::new(egui::FontData::from_static(bytes)));
            for family in [egui::FontFamily::Proportional, egui::FontFamily::Monospace] {
                fonts.families.entry(family).or_default().insert(0, "system".into());
            }
            egui_ctx.set_fonts(fonts);
        }
        let egui_state = egui_winit::State::new(
            egui_ctx.clone(),
            egui::ViewportId::ROOT,
            &window,
            Some(window.scale_factor() as f32),
            None,
            Some(device.limits().max_texture_dimension_2d as usize),
        );
        let egui_renderer = egui_wgpu::Renderer::new(&device, format, Default::default());
        let ctx = GpuContext::from_device(adapter.clone(), device.clone(), queue.clone());
        // The GPU target is sampled as it is: only a plain (non-sRGB) image keeps colors as
        // the CPU path shows them.
        let gpu_ok = image_format == wgpu::TextureFormat::Rgba8Unorm;
        let want = match on {
            ReprojectOn::Auto => !ctx.is_software(),
            ReprojectOn::Cpu => false,
            ReprojectOn::Gpu => true,
        };
        if on == ReprojectOn::Gpu && !gpu_ok {
            tracing::warn!("the surface is sRGB-only: reprojecting on the CPU");
        }
        let gpu = (want && gpu_ok).then(|| GpuWarp {
            rp: GpuReprojector::with_format(&ctx, image_format),
            shown_ts: None,
            bind: None,
        });
        tracing::info!("window: reprojecting on the {}", if gpu.is_some() { "GPU" } else { "CPU" });
        Ok(Self {
            window,
            surface,
            device,
            queue,
            config,
            pipeline,
            layout,
            sampler,
            image: None,
            image_format,
            gpu,
            show_gpu: false,
            egui_ctx,
            egui_state,
            egui_renderer,
        })
    }

    fn resize(&mut self, w: u32, h: u32) {
        if w > 0 && h > 0 {
            self.config.width = w;
            self.config.height = h;
            self.surface.configure(&self.device, &self.config);
        }
    }

    /// Reprojects `frame` on the GPU into its own target, uploading the frame's textures only
    /// when it is new, and shows that target.
    fn warp_gpu(&mut self, frame: &reprojection::Frame25D, cam: &Camera, method: Method) {
        let Some(g) = self.gpu.as_mut() else { return };
        if g.shown_ts != Some(frame.timestamp_ns) {
            g.rp.upload(frame);
            g.shown_ts = Some(frame.timestamp_ns);
        }
        let mut enc = self.device.create_command_encoder(&Default::default());
        g.rp.draw(&mut enc, 0, cam, method);
        self.queue.submit([enc.finish()]);
        let (w, h) = (cam.viewport.width(), cam.viewport.height());
        if g.bind.as_ref().is_none_or(|(_, bw, bh)| (*bw, *bh) != (w, h)) {
            let tex = g.rp.target_texture(0).expect("drawn above");
            let view = tex.create_view(&Default::default());
            let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("gpu frame"),
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(&view) },
                    wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::Sampler(&self.sampler) },
                ],
            });
            g.bind = Some((bg, w, h));
        }
        self.show_gpu = true;
    }

    /// Uploads the displayed image; only the texture changes between frames (thesis 6.2.1).
    fn upload(&mut self, rgba: &[u8], w: u32, h: u32) {
        self.show_gpu = false;
        if self.image.as_ref().is_none_or(|(_, _, iw, ih)| (*iw, *ih) != (w, h)) {
            let tex = self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("frame"),
                size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: self.image_format,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let view = tex.create_view(&Default::default());
            let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("frame"),
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(&view) },
                    wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::Sampler(&self.sampler) },
                ],
            });
            self.image = Some((tex, bg, w, h));
        }
        let (tex, ..) = self.image.as_ref().expect("created above");
        self.queue.write_texture(
            tex.as_image_copy(),
            rgba,
            wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(w * 4), rows_per_image: Some(h) },
            wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
        );
    }

    fn draw(&mut self, hud: impl FnMut(&egui::Context)) -> Result<()> {
        let frame = match self.surface.get_current_texture() {
            wgpu::CurrentSurfaceTexture::Success(f) | wgpu::CurrentSurfaceTexture::Suboptimal(f) => f,
            other => {
                self.surface.configure(&self.device, &self.config);
                tracing::debug!("surface: {other:?}");
                return Ok(());
            }
        };
        let view = frame.texture.create_view(&Default::default());
        let raw_input = self.egui_state.take_egui_input(&self.window);
        let out = self.egui_ctx.run_pass(raw_input, hud);
        self.egui_state.handle_platform_output(&self.window, out.platform_output);
        let jobs = self.egui_ctx.tessellate(out.shapes, out.pixels_per_point);
        let screen = egui_wgpu::ScreenDescriptor {
            size_in_pixels: [self.config.width, self.config.height],
            pixels_per_point: out.pixels_per_point,
        };
        for (id, deltas) in &out.textures_delta.set {
            for delta in deltas {
                self.egui_renderer.update_texture(&self.device, &self.queue, *id, delta);
            }
        }
        let mut enc = self.device.create_command_encoder(&Default::default());
        let cmds = self.egui_renderer.update_buffers(&self.device, &self.queue, &mut enc, &jobs, &screen);
        {
            let mut pass = enc
                .begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("display"),
                    color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                        view: &view,
                        resolve_target: None,
                        depth_slice: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                            store: wgpu::StoreOp::Store,
                        },
                    })],
                    ..Default::default()
                })
                .forget_lifetime();
            let gpu_bind = self.gpu.as_ref().and_then(|g| g.bind.as_ref()).filter(|_| self.show_gpu);
            if let Some(bg) = gpu_bind.map(|(bg, ..)| bg).or(self.image.as_ref().map(|(_, bg, ..)| bg)) {
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, bg, &[]);
                pass.draw(0..3, 0..1);
            }
            self.egui_renderer.render(&mut pass, &jobs, &screen);
        }
        self.queue.submit(cmds.into_iter().chain([enc.finish()]));
        self.window.pre_present_notify();
        self.queue.present(frame);
        for id in &out.textures_delta.free {
            self.egui_renderer.free_texture(id);
        }
        Ok(())
    }
}

struct App<'c> {
    client: &'c Client,
    stereo: Option<Stereo<'c>>,
    reprojector_right: Reprojector,
    packed: Vec<u8>,
    opts: WindowOptions,
    gfx: Option<Gfx>,
    error: Option<anyhow::Error>,
    orbit: Orbit,
    drag: Option<MouseButton>,
    cursor: (f64, f64),
    reprojector: Reprojector,
    reproject: bool,
    tf_index: usize,
    latency_index: usize,
    start: Instant,
    frames: u64,
    fps: Rate,
    server: Rate,
    holes: f64,
    age_ms: f64,
}

impl App<'_> {
    fn viewport(&self) -> Viewport {
        let (w, h) = self.gfx.as_ref().map_or(self.opts.size, |g| (g.config.width, g.config.height));
        Viewport::new(w, h)
    }

    fn key(&mut self, key: &Key, el: &ActiveEventLoop) {
        match key {
            Key::Named(NamedKey::Escape) => el.exit(),
            Key::Character(c) => match c.to_lowercase().as_str() {
                "h" => {
                    let all = DepthHeuristic::ALL;
                    let i = all.iter().position(|h| *h == self.opts.heuristic).unwrap_or(0);
                    self.opts.heuristic = all[(i + 1) % all.len()];
                }
                "m" => {
                    self.opts.method = if self.opts.method == Method::Points { Method::Mesh } else { Method::Points };
                }
                "t" if !self.opts.tfs.is_empty() => {
                    self.tf_index = (self.tf_index + 1) % self.opts.tfs.len();
                    self.client.set_transfer_function(&self.opts.tfs[self.tf_index]);
                }
                "l" => {
                    self.latency_index = (self.latency_index + 1) % LATENCIES.len();
                    let l = LATENCIES[self.latency_index];
                    let p = LinkParams { latency_ms: l / 2.0, jitter: self.opts.jitter, bandwidth_mbit: None };
                    self.client.set_links(p, p);
                    self.opts.latency_ms = l;
                }
                "r" => self.reproject = !self.reproject,
                _ => {}
            },
            _ => {}
        }
    }

    /// Powerwall output: frame-sequential shows one eye per frame (left first); the packed modes
    /// put both eyes side by side or top and bottom into one image.
    fn redraw_stereo(&mut self, st_wall: &super::powerwall::Wall, head: &super::powerwall::Head, clients: &[&Client]) {
        use super::powerwall::{matched, request_stereo, Output};
        let vp = self.viewport();
        let (w, h) = (vp.width(), vp.height());
        let (ew, eh) = match st_wall.output {
            Output::FrameSequential => (w, h),
            Output::SideBySide => ((w / 2).max(1), h),
            Output::TopBottom => (w, (h / 2).max(1)),
        };
        let cams = st_wall.eyes(&head.pose(self.start.elapsed().as_secs_f64()), Viewport::new(ew, eh));
        request_stereo(clients, self.client.now_ns(), &cams, self.opts.heuristic);
        let Some((lp, li, rp, ri)) = matched(clients) else { return };
        let frames = [&lp.eyes[li], &rp.eyes[ri]];
        self.age_ms = self.client.now_ns().saturating_sub(lp.timestamp_ns) as f64 * 1e-6;
        let method = self.opts.method;
        let gfx = self.gfx.as_mut().expect("redraw after resume");
        if st_wall.output == Output::FrameSequential {
            let e = (self.frames % 2) as usize;
            let rp = if e == 0 { &mut self.reprojector } else { &mut self.reprojector_right };
            let img = rp.reproject(frames[e], &cams[e], method);
            gfx.upload(&img.color, img.width, img.height);
            return;
        }
        let l = self.reprojector.reproject(frames[0], &cams[0], method);
        let r = self.reprojector_right.reproject(frames[1], &cams[1], method);
        self.packed.clear();
        match st_wall.output {
            Output::TopBottom => self.packed.extend(l.color.iter().chain(&r.color)),
            _ => {
                let row = ew as usize * 4;
                for y in 0..eh as usize {
                    self.packed.extend_from_slice(&l.color[y * row..(y + 1) * row]);
                    self.packed.extend_from_slice(&r.color[y * row..(y + 1) * row]);
                }
            }
        }
        let (pw, ph) = if st_wall.output == Output::TopBottom { (ew, 2 * eh) } else { (2 * ew, eh) };
        gfx.upload(&self.packed, pw, ph);
    }

    fn redraw(&mut self) -> Result<()> {
        if let Some(st) = self.stereo.as_ref().map(|s| (s.wall, s.head, s.clients)) {
            self.redraw_stereo(st.0, st.1, st.2);
            return self.draw_hud();
        }
        let vp = self.viewport();
        let cam = self.orbit.camera(self.opts.radius, vp);
        self.client.request(super::request(self.client.now_ns(), &cam, self.opts.heuristic));
        let pair = self.client.slot().latest();
        if let Some(pair) = &pair {
            let frame = &pair.eyes[0];
            self.age_ms = self.client.now_ns().saturating_sub(pair.timestamp_ns) as f64 * 1e-6;
            let gfx = self.gfx.as_mut().expect("redraw after resume");
            if self.reproject && gfx.gpu.is_some() {
                // The hole share needs a read-back: not worth it every frame.
                self.holes = f64::NAN;
                gfx.warp_gpu(frame, &cam, self.opts.method);
            } else if self.reproject {
                let img = self.reprojector.reproject(frame, &cam, self.opts.method);
                // Without ground truth in the window: pixels the warp lost, as a share of the
                // frame's depth pixels.
                let src = frame.depth_coverage() * frame.pixel_count() as f64;
                let filled = (img.hole.len() - img.hole_count()) as f64;
                self.holes = if src > 0.0 { (1.0 - filled / src).max(0.0) } else { 0.0 };
                gfx.upload(&img.color, img.width, img.height);
            } else {
                self.holes = 0.0;
                gfx.upload(&frame.color, frame.width, frame.height);
            }
        }
        self.draw_hud()
    }

    fn draw_hud(&mut self) -> Result<()> {
        let fps = self.fps.update(self.frames);
        let server_fps = self.server.update(self.client.stats().pairs_received.load(Ordering::Relaxed));
        let stereo = self.stereo.as_ref().map(|s| s.wall.output.name());
        let (heuristic, method, latency, age, holes, reproject) =
            (self.opts.heuristic, self.opts.method, self.opts.latency_ms, self.age_ms, self.holes, self.reproject);
        let tf = self.opts.tfs.get(self.tf_index).cloned().unwrap_or_default();
        let gfx = self.gfx.as_mut().expect("redraw after resume");
        let on = if gfx.show_gpu { "gpu" } else { "cpu" };
        gfx.draw(|ctx| {
            egui::Window::new("voxwarp").default_pos([10.0, 10.0]).resizable(false).show(ctx, |ui| {
                ui.label(format!("display {fps:.0} fps · server {server_fps:.1} fps"));
                ui.label(format!("frame age {age:.0} ms · link {latency:.0} ms round trip"));
                let holes = if holes.is_nan() { "-".to_string() } else { format!("{:.1}", holes * 100.0) };
                ui.label(format!(
                    "holes {holes} % · {} on the {on}",
                    if reproject { method.name() } else { "no reprojection" }
                ));
                ui.label(format!("heuristic {heuristic} · tf {tf}"));
                if let Some(out) = stereo {
                    ui.label(format!("stereo {out}, left eye first"));
                }
                ui.small("drag: orbit · right drag: pan · wheel: zoom · H M T L R");
            });
        })?;
        self.frames += 1;
        Ok(())
    }
}

impl ApplicationHandler for App<'_> {
    fn resumed(&mut self, el: &ActiveEventLoop) {
        if self.gfx.is_some() {
            return;
        }
        let attrs = Window::default_attributes()
            .with_title("voxwarp")
            .with_inner_size(winit::dpi::PhysicalSize::new(self.opts.size.0, self.opts.size.1));
        let made = el
            .create_window(attrs)
            .map_err(|e| anyhow!("cannot create a window: {e}"))
            .and_then(|w| Gfx::new(Arc::new(w), self.opts.reproject_on));
        match made {
            Ok(g) => self.gfx = Some(g),
            Err(e) => {
                self.error = Some(e);
                el.exit();
            }
        }
    }

    fn window_event(&mut self, el: &ActiveEventLoop, _id: WindowId, event: WindowEvent) {
        let Some(gfx) = self.gfx.as_mut() else { return };
        if gfx.egui_state.on_window_event(&gfx.window, &event).consumed {
            return;
        }
        match event {
            WindowEvent::CloseRequested => el.exit(),
            WindowEvent::Resized(s) => gfx.resize(s.width, s.height),
            WindowEvent::MouseInput { state, button, .. } => {
                self.drag = (state == ElementState::Pressed).then_some(button);
            }
            WindowEvent::CursorMoved { position, .. } => {
                let (dx, dy) = (position.x - self.cursor.0, position.y - self.cursor.1);
                self.cursor = (position.x, position.y);
                match self.drag {
                    Some(MouseButton::Left) => {
                        self.orbit.yaw += dx * 0.3;
                        self.orbit.pitch = (self.orbit.pitch + dy * 0.3).clamp(-89.0, 89.0);
                    }
                    Some(MouseButton::Right) => {
                        let s = 2.0 * self.opts.radius / self.viewport().h;
                        self.orbit.pan.0 += dx * s;
                        self.orbit.pan.1 -= dy * s;
                    }
                    _ => {}
                }
            }
            WindowEvent::MouseWheel { delta, .. } => {
                let d = match delta {
                    MouseScrollDelta::LineDelta(_, y) => y as f64,
                    MouseScrollDelta::PixelDelta(p) => p.y / 40.0,
                };
                self.orbit.distance = (self.orbit.distance * 0.9f64.powf(d)).clamp(0.2, 10.0);
            }
            WindowEvent::KeyboardInput { event, .. } if event.state == ElementState::Pressed => {
                self.key(&event.logical_key, el)
            }
            WindowEvent::RedrawRequested => {
                if let Err(e) = self.redraw() {
                    self.error = Some(e);
                    el.exit();
                }
            }
            _ => {}
        }
    }

    fn about_to_wait(&mut self, el: &ActiveEventLoop) {
        if self.opts.seconds.is_some_and(|s| self.start.elapsed() >= Duration::from_secs_f64(s)) {
            el.exit();
            return;
        }
        if let Some(g) = &self.gfx {
            g.window.request_redraw();
        }
    }
}
