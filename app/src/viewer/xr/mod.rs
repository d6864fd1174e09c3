//! `--mode openxr`: a head-tracked OpenXR session through the Khronos loader.
//!
//! - [`seam`]: the loop's logic without a runtime (poses, fovs, timestamps, lifecycle);
//! - [`vulkan`]: the FFI: the loader, XR_KHR_vulkan_enable2 interop with wgpu, the session,
//!   swapchain images as wgpu textures, xrEndFrame with depth infos (all the `unsafe`);
//! - this module: the display core's OpenXR driver, in named steps: [`XrApp::open`],
//!   [`XrApp::poll_events`], `xrWaitFrame`, [`XrApp::locate`] (the predicted display time
//!   locates the views and stamps the stereo request), [`input`] (the hands at that time:
//!   grab, trigger, thumbstick), the core's `begin` (request and match),
//!   [`XrApp::draw_eyes`] (the GPU warp into each eye's swapchain image), and `end_frame`
//!   (a projection layer, with depth where the runtime offers XR_KHR_composition_layer_depth).

mod input;
pub mod seam;
mod vulkan;

use super::core::eye::GpuEye;
use super::core::log::DisplayStats;
use super::core::session::{LockstepDepth, Session};
use super::core::{DisplayCore, Layout, Tick};
use crate::output::write_serialized;
use anyhow::{anyhow, Context, Result};
use ash::vk;
use glam::{DQuat, DVec3};
use net::client::Client;
use openxr as xr;
use reprojection::reproject::Method;
use reprojection::{DepthHeuristic, Fov, Viewport};
use seam::{Lifecycle, Step, XrState, XrView};
use std::path::PathBuf;
use std::time::{Duration, Instant};

const VIEW_TYPE: xr::ViewConfigurationType = xr::ViewConfigurationType::PRIMARY_STEREO;
const NEAR: f64 = 0.05;
const FAR: f64 = 100.0;

pub struct XrOptions {
    /// The transfer function shown first; the trigger cycles from it.
    pub tf: String,
    /// Stop (xrRequestExitSession) after this many frames; `None`: when the runtime ends it.
    pub frames: Option<usize>,
    pub method: Method,
    pub heuristic: DepthHeuristic,
    /// The volume's distance ahead of the space's origin and its size, in metres.
    pub distance: f64,
    pub size: f64,
    pub out: PathBuf,
    /// Let the governor step down (mesh → points) when the frame work nears the budget.
    pub adapt: bool,
    /// The latency-hiding levers. With prediction, the views are located at the predicted
    /// time, so the runtime's own predictor is used.
    pub levers: crate::viewer::core::Levers,
    /// Give up when no frame came within this long.
    pub connect_timeout: Duration,
}

/// Why a session did not run.
#[derive(Debug)]
pub enum XrError {
    /// No loader, no runtime, no HMD, or a runtime refusing Vulkan: the caller may fall back.
    Unavailable(String),
    Failed(anyhow::Error),
}

impl From<anyhow::Error> for XrError {
    fn from(e: anyhow::Error) -> Self {
        XrError::Failed(e)
    }
}

impl From<xr::sys::Result> for XrError {
    fn from(e: xr::sys::Result) -> Self {
        XrError::Failed(anyhow!("OpenXR call failed: {e}"))
    }
}

fn unavailable(what: &str) -> impl Fn(xr::sys::Result) -> XrError + '_ {
    move |e| XrError::Unavailable(format!("{what}: {e:?} ({e})"))
}

fn state(s: xr::SessionState) -> Option<XrState> {
    Some(match s {
        xr::SessionState::IDLE => XrState::Idle,
        xr::SessionState::READY => XrState::Ready,
        xr::SessionState::SYNCHRONIZED => XrState::Synchronized,
        xr::SessionState::VISIBLE => XrState::Visible,
        xr::SessionState::FOCUSED => XrState::Focused,
        xr::SessionState::STOPPING => XrState::Stopping,
        xr::SessionState::LOSS_PENDING => XrState::LossPending,
        xr::SessionState::EXITING => XrState::Exiting,
        _ => return None,
    })
}

fn xr_view(v: &xr::View) -> XrView {
    let (o, p) = (v.pose.orientation, v.pose.position);
    XrView {
        orientation: DQuat::from_xyzw(o.x as f64, o.y as f64, o.z as f64, o.w as f64),
        position: DVec3::new(p.x as f64, p.y as f64, p.z as f64),
        fov: Fov {
            left: v.fov.angle_left as f64,
            right: v.fov.angle_right as f64,
            up: v.fov.angle_up as f64,
            down: v.fov.angle_down as f64,
        },
    }
}

/// Swapchain formats voxwarp can draw into, best first.
fn color_format(offered: &[u32]) -> Option<(u32, wgpu::TextureFormat)> {
    [
        (vk::Format::R8G8B8A8_UNORM, wgpu::TextureFormat::Rgba8Unorm),
        (vk::Format::B8G8R8A8_UNORM, wgpu::TextureFormat::Bgra8Unorm),
        (vk::Format::R8G8B8A8_SRGB, wgpu::TextureFormat::Rgba8UnormSrgb),
        (vk::Format::B8G8R8A8_SRGB, wgpu::TextureFormat::Bgra8UnormSrgb),
    ]
    .into_iter()
    .find(|(f, _)| offered.contains(&(f.as_raw() as u32)))
    .map(|(f, w)| (f.as_raw() as u32, w))
}

/// One eye's swapchains (color, and depth where the runtime takes depth layers).
struct EyeChain {
    swapchain: xr::Swapchain<xr::Vulkan>,
    images: Vec<wgpu::Texture>,
    depth: Option<(xr::Swapchain<xr::Vulkan>, Vec<wgpu::Texture>)>,
}

/// `report.json` of an OpenXR session.
#[derive(Clone, Debug, serde::Serialize)]
pub struct XrReport {
    pub mode: &'static str,
    pub runtime: String,
    pub adapter: String,
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    pub rendered_frames: usize,
    pub frames_with_pair: usize,
    /// Frames whose located views were not valid: they submitted no layer.
    pub invalid_views: usize,
    pub depth_layer: bool,
    /// The controller profiles the runtime took bindings for (empty: no hands).
    pub controller_profiles: Vec<&'static str>,
    /// The profile of the controller in the right hand at the end, as the runtime says.
    pub controller: Option<String>,
    pub states: Vec<String>,
    pub display_fps: f64,
    /// Left after STOPPING without the runtime's EXITING (timed out).
    pub exit_timed_out: bool,
    #[serde(flatten)]
    pub display: DisplayStats,
}

/// How long to wait for EXITING after STOPPING before leaving anyway.
const EXIT_TIMEOUT: Duration = Duration::from_secs(5);

/// An open OpenXR session with its swapchains, ready for the frame loop.
struct XrApp {
    /// First: its spaces hold the session, which goes before `ctx`.
    hands: Option<input::XrHands>,
    instance: xr::Instance,
    props: xr::InstanceProperties,
    session: xr::Session<xr::Vulkan>,
    waiter: xr::FrameWaiter,
    stream: xr::FrameStream<xr::Vulkan>,
    space: xr::Space,
    blend: xr::EnvironmentBlendMode,
    chains: Vec<EyeChain>,
    format: wgpu::TextureFormat,
    depth_ok: bool,
    ctx: reprojection::gpu::GpuContext,
    size: (u32, u32),
    life: Lifecycle,
    events: xr::EventDataBuffer,
    states: Vec<String>,
    stopping_since: Option<Instant>,
    exit_timed_out: bool,
    invalid_views: usize,
}

/// Runs one session against `client` (one stereo server) and writes `report.json` and
/// `frames.jsonl`.
pub fn run(client: &Client, o: &XrOptions) -> Result<XrReport, XrError> {
    let mut app = XrApp::open()?;
    let (w, h) = app.size;
    let session = Session::new(vec![client], true, o.heuristic, LockstepDepth::Auto);
    let eyes = (0..2).map(|_| GpuEye::new(&app.ctx, app.format)).collect();
    // 90 Hz until the runtime says its period.
    let mut core = DisplayCore::new(session, eyes, Layout::PerEye, o.method, 90.0, o.adapt, 1)?;
    core.set_levers(o.levers);
    core.hands = crate::viewer::core::grab::Hands::new(&o.tf);
    let model = seam::volume_model(o.distance, o.size);
    let vp = Viewport::new(w, h);
    let (mut frames, mut rendered, mut with_pair) = (0usize, 0usize, 0usize);
    let mut first_time: Option<i64> = None;
    let mut gave_up = None;
    let start = Instant::now();
    loop {
        if app.poll_events()? == Flow::Exit {
            break;
        }
        if !app.life.frames_run() {
            if start.elapsed() > Duration::from_secs(60) && frames == 0 {
                return Err(anyhow!("the session never became ready within 60 s").into());
            }
            std::thread::sleep(Duration::from_millis(5));
            continue;
        }
        if o.frames.is_some_and(|n| frames >= n) && !app.life.exit_requested {
            app.session.request_exit()?;
            app.life.exit_requested = true;
        }
        let waited = start.elapsed();
        if waited >= o.connect_timeout
            && client.stats().pairs_received.load(std::sync::atomic::Ordering::Relaxed) == 0
            && !app.life.exit_requested
        {
            // The session ends cleanly; the caller says why.
            app.session.request_exit()?;
            app.life.exit_requested = true;
            gave_up =
                Some(crate::viewer::core::headless::NoFrame { waited_s: waited.as_secs_f64(), degenerate_poses: 0 });
        }
        let fs = app.waiter.wait()?;
        app.stream.begin()?;
        frames += 1;
        let display_time = fs.predicted_display_time;
        if !fs.should_render || !app.life.visible() {
            app.stream.end(display_time, app.blend, &[])?;
            continue;
        }
        let Some((views, xv)) = app.locate(display_time)? else {
            app.stream.end(display_time, app.blend, &[])?;
            continue;
        };
        let t0 = *first_time.get_or_insert(display_time.as_nanos());
        let period = fs.predicted_display_period.as_nanos().max(1);
        let tick = Tick {
            vsync: ((display_time.as_nanos() - t0).max(0) / period) as u64,
            t_ms: (display_time.as_nanos() - t0) as f64 * 1e-6,
            due_ns: seam::request_timestamp(display_time.as_nanos()),
        };
        if let Some(hands) = &app.hands {
            let controllers = hands.read(&app.session, &app.space, display_time)?;
            core.hand_input(&controllers, model.inverse(), tick.t_ms);
        }
        let cams = seam::eye_cameras(&xv, model, vp, NEAR, FAR);
        // The request's views: located at the time its frame will be seen.
        let horizon = core.horizon_ms();
        let ahead = if horizon > 0.0 {
            app.locate(xr::Time::from_nanos(display_time.as_nanos() + (horizon * 1e6) as i64))?
        } else {
            None
        };
        let (request, used) = match ahead {
            Some((_, av)) => (seam::eye_cameras(&av, model, vp, NEAR, FAR), horizon),
            None => (cams, 0.0),
        };
        let plan = core.begin_with(&tick, &cams, &request, used);
        with_pair += plan.is_some() as usize;
        app.draw_eyes(&mut core, plan.as_ref(), &cams)?;
        let chains: Vec<_> = app.chains.iter().map(|c| (&c.swapchain, c.depth.as_ref().map(|d| &d.0))).collect();
        vulkan::end_frame(
            &app.instance,
            &app.session,
            &app.space,
            display_time,
            app.blend,
            &views,
            &chains,
            (w, h),
            (NEAR, FAR),
        )
        .map_err(|r| XrError::Failed(anyhow!("xrEndFrame: {r}")))?;
        core.end(&tick);
        rendered += 1;
    }
    if let Some(nf) = gave_up {
        return Err(XrError::Failed(nf.into()));
    }
    let elapsed = start.elapsed().as_secs_f64();
    let controller = app.hands.as_ref().and_then(|h| h.profile_in_use(&app.instance, &app.session));
    let report = XrReport {
        mode: "openxr",
        runtime: format!("{} {}", app.props.runtime_name, app.props.runtime_version),
        adapter: app.ctx.describe(),
        width: w,
        height: h,
        frames,
        rendered_frames: rendered,
        frames_with_pair: with_pair,
        invalid_views: app.invalid_views,
        depth_layer: app.depth_ok,
        controller_profiles: app.hands.as_ref().map_or(vec![], |h| h.profiles.clone()),
        controller,
        states: app.states.clone(),
        display_fps: frames as f64 / elapsed.max(1e-9),
        exit_timed_out: app.exit_timed_out,
        display: core.stats(),
    };
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    core.log.write_jsonl(&o.out.join("frames.jsonl"))?;
    write_serialized(&o.out.join("report.json"), &report)?;
    Ok(report)
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Flow {
    Run,
    Exit,
}

impl XrApp {
    /// Loader, instance, system, Vulkan shared with wgpu, session, space and swapchains.
    fn open() -> Result<Self, XrError> {
        let entry = vulkan::load_loader().map_err(|e| {
            XrError::Unavailable(format!(
                "cannot load the OpenXR loader libopenxr_loader.so.1 ({e}); install libopenxr-loader1"
            ))
        })?;
        let offered = entry.enumerate_extensions().map_err(unavailable("xrEnumerateInstanceExtensionProperties"))?;
        if !offered.khr_vulkan_enable2 {
            return Err(XrError::Unavailable("the runtime does not offer XR_KHR_vulkan_enable2 (Vulkan)".into()));
        }
        let mut exts = xr::ExtensionSet::default();
        exts.khr_vulkan_enable2 = true;
        exts.khr_composition_layer_depth = offered.khr_composition_layer_depth;
        let app = xr::ApplicationInfo {
            application_name: "voxwarp",
            application_version: 1,
            engine_name: "voxwarp",
            engine_version: 1,
            api_version: xr::Version::new(1, 0, 0),
        };
        let instance = entry.create_instance(&app, &exts, &[], &()).map_err(unavailable("xrCreateInstance"))?;
        let props = instance.properties().map_err(unavailable("xrGetInstanceProperties"))?;
        let system = instance.system(xr::FormFactor::HEAD_MOUNTED_DISPLAY).map_err(unavailable("xrGetSystem"))?;
        let config_views = instance.enumerate_view_configuration_views(system, VIEW_TYPE)?;
        if config_views.len() != 2 {
            return Err(anyhow!("the stereo view configuration has {} views", config_views.len()).into());
        }
        let (w, h) = (config_views[0].recommended_image_rect_width, config_views[0].recommended_image_rect_height);
        let blend = *instance
            .enumerate_environment_blend_modes(system, VIEW_TYPE)?
            .first()
            .ok_or_else(|| anyhow!("the runtime offers no environment blend mode"))?;
        let vk = vulkan::create(&instance, system).map_err(|e| match e.downcast_ref::<vulkan::VulkanRefused>() {
            Some(r) => XrError::Unavailable(r.to_string()),
            None => XrError::Failed(e),
        })?;
        let ctx = vk.ctx.clone();
        // The session is dropped before `ctx`: both are fields of the returned `XrApp`, the
        // session declared first.
        let (session, waiter, stream) = vulkan::create_session(&instance, system, &vk)?;
        let space = session.create_reference_space(xr::ReferenceSpaceType::LOCAL, xr::Posef::IDENTITY)?;
        let formats = session.enumerate_swapchain_formats()?;
        let (vk_format, format) = color_format(&formats)
            .ok_or_else(|| anyhow!("no swapchain format voxwarp can draw into among {formats:?}"))?;
        let depth_ok = exts.khr_composition_layer_depth && formats.contains(&(vk::Format::D32_SFLOAT.as_raw() as u32));
        let make = |fmt: u32, usage: xr::SwapchainUsageFlags, wfmt: wgpu::TextureFormat, uses: wgpu::TextureUses| {
            let info = xr::SwapchainCreateInfo {
                create_flags: xr::SwapchainCreateFlags::EMPTY,
                usage_flags: usage,
                format: fmt,
                sample_count: 1,
                width: w,
                height: h,
                face_count: 1,
                array_size: 1,
                mip_count: 1,
            };
            vulkan::swapchain_textures(&session, &ctx, &info, wfmt, uses)
        };
        let mut chains = Vec::new();
        for _ in 0..2 {
            let (swapchain, images) = make(
                vk_format,
                xr::SwapchainUsageFlags::COLOR_ATTACHMENT | xr::SwapchainUsageFlags::TRANSFER_SRC,
                format,
                wgpu::TextureUses::COLOR_TARGET,
            )?;
            let depth = if depth_ok {
                Some(make(
                    vk::Format::D32_SFLOAT.as_raw() as u32,
                    xr::SwapchainUsageFlags::DEPTH_STENCIL_ATTACHMENT,
                    wgpu::TextureFormat::Depth32Float,
                    wgpu::TextureUses::DEPTH_STENCIL_WRITE,
                )?)
            } else {
                None
            };
            chains.push(EyeChain { swapchain, images, depth });
        }
        let hands = match input::XrHands::new(&instance, &session) {
            Ok(h) => Some(h),
            Err(e) => {
                tracing::warn!("OpenXR: no hands ({e:?}); the volume stays where it is");
                None
            }
        };
        tracing::info!(
            "OpenXR: {} {}, {w}x{h} per eye, {format:?}, depth layer {}, on {}",
            props.runtime_name,
            props.runtime_version,
            if depth_ok { "on" } else { "off" },
            ctx.describe()
        );
        Ok(Self {
            hands,
            session,
            instance,
            props,
            waiter,
            stream,
            space,
            blend,
            chains,
            format,
            depth_ok,
            ctx,
            size: (w, h),
            life: Lifecycle::default(),
            events: xr::EventDataBuffer::new(),
            states: Vec::new(),
            stopping_since: None,
            exit_timed_out: false,
            invalid_views: 0,
        })
    }

    /// Session state changes: begin, end, leave. Leaves after [`EXIT_TIMEOUT`] when the
    /// runtime never sends EXITING after STOPPING.
    fn poll_events(&mut self) -> Result<Flow, XrError> {
        while let Some(ev) = self.instance.poll_event(&mut self.events)? {
            match ev {
                xr::Event::SessionStateChanged(e) => {
                    let Some(s) = state(e.state()) else { continue };
                    self.states.push(format!("{s:?}"));
                    match self.life.on_state(s) {
                        Step::Begin => {
                            self.session.begin(VIEW_TYPE)?;
                        }
                        Step::End => {
                            self.session.end()?;
                            self.stopping_since = Some(Instant::now());
                        }
                        Step::Exit => return Ok(Flow::Exit),
                        Step::Nothing => {}
                    }
                }
                xr::Event::InstanceLossPending(_) => return Ok(Flow::Exit),
                _ => {}
            }
        }
        if self.stopping_since.is_some_and(|t| t.elapsed() > EXIT_TIMEOUT) {
            tracing::warn!("OpenXR: no EXITING within {EXIT_TIMEOUT:?} of STOPPING; leaving");
            self.exit_timed_out = true;
            return Ok(Flow::Exit);
        }
        Ok(Flow::Run)
    }

    /// The views at `time`, checked: `None` when the runtime says orientation or position is
    /// not valid (or a pose or fov is not finite). Such a frame submits no layer, since a layer
    /// must carry the pose its image was drawn for (the compositor keeps showing the last one).
    fn locate(&mut self, time: xr::Time) -> Result<Option<(Vec<xr::View>, [XrView; 2])>, XrError> {
        let (flags, views) = self.session.locate_views(VIEW_TYPE, time, &self.space)?;
        if views.len() != 2 {
            return Err(anyhow!("xrLocateViews gave {} views", views.len()).into());
        }
        let valid = flags.contains(xr::ViewStateFlags::ORIENTATION_VALID | xr::ViewStateFlags::POSITION_VALID);
        let finite = views.iter().all(|v| {
            let (o, p, f) = (v.pose.orientation, v.pose.position, v.fov);
            [o.x, o.y, o.z, o.w, p.x, p.y, p.z, f.angle_left, f.angle_right, f.angle_up, f.angle_down]
                .iter()
                .all(|x| x.is_finite())
                && f.angle_left < f.angle_right
                && f.angle_down < f.angle_up
        });
        if !(valid && finite) {
            self.invalid_views += 1;
            return Ok(None);
        }
        let xv = [xr_view(&views[0]), xr_view(&views[1])];
        Ok(Some((views, xv)))
    }

    /// Acquires each eye's images, warps the plan's frames into them, submits and releases.
    fn draw_eyes(
        &mut self,
        core: &mut DisplayCore<'_, GpuEye>,
        plan: Option<&super::core::Plan>,
        cams: &[reprojection::Camera; 2],
    ) -> Result<(), XrError> {
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        for (e, chain) in self.chains.iter_mut().enumerate() {
            // The plan's cameras carry the volume's pose (a grab), the located ones don't.
            let (method, cam) =
                plan.map_or((Method::Points, cams[e]), |p| (p.method_onto(e, p.cams[e].viewport), p.cams[e]));
            let i = chain.swapchain.acquire_image()?;
            chain.swapchain.wait_image(xr::Duration::INFINITE)?;
            let color = chain.images[i as usize].create_view(&Default::default());
            let depth = match &mut chain.depth {
                Some((sc, imgs)) => {
                    let d = sc.acquire_image()?;
                    sc.wait_image(xr::Duration::INFINITE)?;
                    Some(imgs[d as usize].create_view(&Default::default()))
                }
                None => None,
            };
            // Before the first pair the pass still clears the image.
            core.eyes[e].draw_into(&mut enc, &color, depth.as_ref(), &cam, method);
        }
        self.ctx.queue.submit([enc.finish()]);
        for chain in &mut self.chains {
            chain.swapchain.release_image()?;
            if let Some((sc, _)) = &mut chain.depth {
                sc.release_image()?;
            }
        }
        Ok(())
    }
}
