//! The window's presenter: a wgpu surface (Fifo), each eye's image drawn into its rectangle
//! (a CPU image uploaded with `queue.write_texture`, or a GPU reprojector's target sampled as
//! it is), and the egui HUD on top.

use super::ReprojectOn;
use anyhow::{anyhow, Context, Result};
use reprojection::gpu::GpuContext;
use std::sync::Arc;
use winit::window::Window;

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

pub struct Gfx {
    pub window: Arc<Window>,
    surface: wgpu::Surface<'static>,
    device: wgpu::Device,
    queue: wgpu::Queue,
    pub config: wgpu::SurfaceConfiguration,
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    /// Per eye: the image it shows, uploaded or a GPU target, with its bind group.
    images: [Option<EyeImage>; 2],
    image_format: wgpu::TextureFormat,
    /// The shared device for GPU eyes, when the window reprojects on the GPU.
    pub gpu: Option<GpuContext>,
    pub egui_ctx: egui::Context,
    pub egui_state: egui_winit::State,
    egui_renderer: egui_wgpu::Renderer,
}

struct EyeImage {
    texture: wgpu::Texture,
    bind: wgpu::BindGroup,
    /// Uploaded here (owned) rather than a GPU eye's target.
    owned: bool,
}

impl Gfx {
    pub fn new(window: Arc<Window>, on: ReprojectOn) -> Result<Self> {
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
        let gpu = (want && gpu_ok).then_some(ctx);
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
            images: [None, None],
            image_format,
            gpu,
            egui_ctx,
            egui_state,
            egui_renderer,
        })
    }

    pub fn resize(&mut self, w: u32, h: u32) {
        if w > 0 && h > 0 {
            self.config.width = w;
            self.config.height = h;
            self.surface.configure(&self.device, &self.config);
        }
    }

    /// The format GPU eyes draw in: sampled as it is, so it must be plain (not sRGB).
    pub fn image_format(&self) -> wgpu::TextureFormat {
        self.image_format
    }

    fn bind(&self, view: &wgpu::TextureView) -> wgpu::BindGroup {
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("eye image"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(view) },
                wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::Sampler(&self.sampler) },
            ],
        })
    }

    /// Shows a GPU eye's target for eye `e`; the bind group is made again only when the
    /// target changed (a resize).
    pub fn show_texture(&mut self, e: usize, tex: &wgpu::Texture) {
        if self.images[e].as_ref().is_some_and(|i| !i.owned && i.texture == *tex) {
            return;
        }
        let bind = self.bind(&tex.create_view(&Default::default()));
        self.images[e] = Some(EyeImage { texture: tex.clone(), bind, owned: false });
    }

    /// Uploads a CPU image for eye `e`; only the texture's contents change between frames
    /// (thesis 6.2.1).
    pub fn upload(&mut self, e: usize, rgba: &[u8], w: u32, h: u32) {
        let fits =
            self.images[e].as_ref().is_some_and(|i| i.owned && (i.texture.width(), i.texture.height()) == (w, h));
        if !fits {
            let texture = self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("eye image"),
                size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: self.image_format,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let bind = self.bind(&texture.create_view(&Default::default()));
            self.images[e] = Some(EyeImage { texture, bind, owned: true });
        }
        let tex = &self.images[e].as_ref().expect("made above").texture;
        self.queue.write_texture(
            tex.as_image_copy(),
            rgba,
            wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(w * 4), rows_per_image: Some(h) },
            wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
        );
    }

    /// Presents: each `(eye, x, y, w, h)` image into its rectangle (pixels, y down), then
    /// the HUD.
    pub fn draw(&mut self, rects: &[(usize, u32, u32, u32, u32)], hud: impl FnMut(&egui::Context)) -> Result<()> {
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
            pass.set_pipeline(&self.pipeline);
            for &(e, x, y, w, h) in rects {
                let Some(img) = &self.images[e] else { continue };
                if w == 0 || h == 0 || x + w > self.config.width || y + h > self.config.height {
                    continue;
                }
                pass.set_viewport(x as f32, y as f32, w as f32, h as f32, 0.0, 1.0);
                pass.set_bind_group(0, &img.bind, &[]);
                pass.draw(0..3, 0..1);
            }
            pass.set_viewport(0.0, 0.0, self.config.width as f32, self.config.height as f32, 0.0, 1.0);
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
