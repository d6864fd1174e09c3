//! `--mode openxr`: a head-tracked OpenXR session through the Khronos loader.
//!
//! - [`seam`]: the loop's logic without a runtime (poses, fovs, timestamps, lifecycle);
//! - [`vulkan`]: XR_KHR_vulkan_enable2 interop with wgpu (all the `unsafe`);
//! - this module: the frame loop. Every frame: xrWaitFrame's predicted display time locates the
//!   views and stamps the stereo request; the newest matched pair is reprojected on the GPU into
//!   each eye's swapchain image; xrEndFrame submits a projection layer, with depth
//!   (XR_KHR_composition_layer_depth) where the runtime offers it.

pub mod seam;
mod vulkan;

use super::powerwall::{matched, request_stereo};
use crate::machine;
use crate::output::{percentile, write_json};
use anyhow::{anyhow, Context, Result};
use ash::vk::{self, Handle};
use glam::{DQuat, DVec3};
use net::client::Client;
use openxr as xr;
use reprojection::gpu::GpuReprojector;
use reprojection::reproject::Method;
use reprojection::{DepthHeuristic, Fov, Viewport};
use seam::{Lifecycle, Step, XrState, XrView};
use serde_json::json;
use std::path::PathBuf;
use std::time::{Duration, Instant};

const VIEW_TYPE: xr::ViewConfigurationType = xr::ViewConfigurationType::PRIMARY_STEREO;
const NEAR: f64 = 0.05;
const FAR: f64 = 100.0;

pub struct XrOptions {
    /// Stop (xrRequestExitSession) after this many frames; `None`: when the runtime ends it.
    pub frames: Option<usize>,
    pub method: Method,
    pub heuristic: DepthHeuristic,
    /// The volume's distance ahead of the space's origin and its size, in metres.
    pub distance: f64,
    pub size: f64,
    pub out: PathBuf,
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

struct Eye {
    swapchain: xr::Swapchain<xr::Vulkan>,
    images: Vec<wgpu::Texture>,
    depth: Option<(xr::Swapchain<xr::Vulkan>, Vec<wgpu::Texture>)>,
    reprojector: GpuReprojector,
    shown_ts: Option<u64>,
}

/// Runs one session against `client` (one stereo server) and writes `report.json`.
pub fn run(client: &Client, o: &XrOptions) -> Result<serde_json::Value, XrError> {
    // SAFETY: the Khronos loader conforms to the OpenXR spec (Debian's libopenxr-loader1).
    let entry = unsafe { xr::Entry::load(&()) }.map_err(|e| {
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
    // SAFETY: the handles were created through this instance and system and live until the
    // session is dropped (wgpu-hal owns them, and `ctx` outlives the session below).
    let (session, mut waiter, mut stream) = unsafe {
        instance.create_session::<xr::Vulkan>(
            system,
            &xr::vulkan::SessionCreateInfo {
                instance: vk.instance.as_raw() as _,
                physical_device: vk.physical_device.as_raw() as _,
                device: vk.device.as_raw() as _,
                queue_family_index: vk.queue_family_index,
                queue_index: 0,
            },
        )
    }?;
    let space = session.create_reference_space(xr::ReferenceSpaceType::LOCAL, xr::Posef::IDENTITY)?;
    let formats = session.enumerate_swapchain_formats()?;
    let (vk_format, format) =
        color_format(&formats).ok_or_else(|| anyhow!("no swapchain format voxwarp can draw into among {formats:?}"))?;
    let depth_ok = exts.khr_composition_layer_depth && formats.contains(&(vk::Format::D32_SFLOAT.as_raw() as u32));
    let make = |fmt: u32, usage: xr::SwapchainUsageFlags, wfmt: wgpu::TextureFormat, uses: wgpu::TextureUses| {
        let sc = session.create_swapchain(&xr::SwapchainCreateInfo {
            create_flags: xr::SwapchainCreateFlags::EMPTY,
            usage_flags: usage,
            format: fmt,
            sample_count: 1,
            width: w,
            height: h,
            face_count: 1,
            array_size: 1,
            mip_count: 1,
        })?;
        let images = sc
            .enumerate_images()?
            .into_iter()
            // SAFETY: each image belongs to `sc`, made above with this format, size and usage
            // on `ctx`'s device; `sc` outlives its textures (both live in one `Eye`).
            .map(|img| unsafe { vulkan::wrap_swapchain_image(&ctx, img, wfmt, uses, w, h) })
            .collect();
        Ok::<_, xr::sys::Result>((sc, images))
    };
    let mut eyes = Vec::new();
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
        let reprojector = GpuReprojector::with_format(&ctx, format);
        eyes.push(Eye { swapchain, images, depth, reprojector, shown_ts: None });
    }
    tracing::info!(
        "OpenXR: {} {}, {w}x{h} per eye, {format:?}, depth layer {}, on {}",
        props.runtime_name,
        props.runtime_version,
        if depth_ok { "on" } else { "off" },
        ctx.describe()
    );
    let model = seam::volume_model(o.distance, o.size);
    let vp = Viewport::new(w, h);
    let mut life = Lifecycle::default();
    let mut events = xr::EventDataBuffer::new();
    let (mut frames, mut rendered, mut with_pair) = (0usize, 0usize, 0usize);
    let mut ages = Vec::new();
    let mut states = Vec::new();
    let start = Instant::now();
    'session: loop {
        while let Some(ev) = instance.poll_event(&mut events)? {
            match ev {
                xr::Event::SessionStateChanged(e) => {
                    let Some(s) = state(e.state()) else { continue };
                    states.push(format!("{s:?}"));
                    match life.on_state(s) {
                        Step::Begin => {
                            session.begin(VIEW_TYPE)?;
                        }
                        Step::End => {
                            session.end()?;
                        }
                        Step::Exit => break 'session,
                        Step::Nothing => {}
                    }
                }
                xr::Event::InstanceLossPending(_) => break 'session,
                _ => {}
            }
        }
        if !life.frames_run() {
            if start.elapsed() > Duration::from_secs(60) && frames == 0 {
                return Err(anyhow!("the session never became ready within 60 s").into());
            }
            std::thread::sleep(Duration::from_millis(5));
            continue;
        }
        if o.frames.is_some_and(|n| frames >= n) && !life.exit_requested {
            session.request_exit()?;
            life.exit_requested = true;
        }
        let fs = waiter.wait()?;
        stream.begin()?;
        frames += 1;
        let display_time = fs.predicted_display_time;
        if !fs.should_render || !life.visible() {
            stream.end(display_time, blend, &[])?;
            continue;
        }
        let (_, views) = session.locate_views(VIEW_TYPE, display_time, &space)?;
        if views.len() != 2 {
            return Err(anyhow!("xrLocateViews gave {} views", views.len()).into());
        }
        let xv = [xr_view(&views[0]), xr_view(&views[1])];
        let cams = seam::eye_cameras(&xv, model, vp, NEAR, FAR);
        let ts = seam::request_timestamp(display_time.as_nanos());
        request_stereo(&[client], ts, &cams, o.heuristic);
        if let Some((lp, li, rp, ri)) = matched(&[client]) {
            with_pair += 1;
            for (e, f) in [&lp.eyes[li], &rp.eyes[ri]].into_iter().enumerate() {
                if eyes[e].shown_ts != Some(f.timestamp_ns) {
                    eyes[e].reprojector.upload(f);
                    eyes[e].shown_ts = Some(f.timestamp_ns);
                }
                ages.push(ts.saturating_sub(f.timestamp_ns) as f64 * 1e-6);
            }
        }
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        let mut index = [0u32; 2];
        let mut depth_index = [0u32; 2];
        for (e, eye) in eyes.iter_mut().enumerate() {
            index[e] = eye.swapchain.acquire_image()?;
            eye.swapchain.wait_image(xr::Duration::INFINITE)?;
            let color = eye.images[index[e] as usize].create_view(&Default::default());
            let depth = match &mut eye.depth {
                Some((sc, imgs)) => {
                    depth_index[e] = sc.acquire_image()?;
                    sc.wait_image(xr::Duration::INFINITE)?;
                    Some(imgs[depth_index[e] as usize].create_view(&Default::default()))
                }
                None => None,
            };
            eye.reprojector.draw_into(&mut enc, 0, &color, depth.as_ref(), &cams[e], o.method, false);
        }
        ctx.queue.submit([enc.finish()]);
        for eye in &mut eyes {
            eye.swapchain.release_image()?;
            if let Some((sc, _)) = &mut eye.depth {
                sc.release_image()?;
            }
        }
        end_frame(&instance, &session, &space, display_time, blend, &views, &eyes, (w, h))?;
        rendered += 1;
    }
    let elapsed = start.elapsed().as_secs_f64();
    let report = json!({
        "mode": "openxr",
        "runtime": format!("{} {}", props.runtime_name, props.runtime_version),
        "adapter": ctx.describe(),
        "width": w, "height": h,
        "frames": frames,
        "rendered_frames": rendered,
        "frames_with_pair": with_pair,
        "depth_layer": depth_ok,
        "states": states,
        "frame_age_ms": {"p50": percentile(&mut ages.clone(), 0.5), "p99": percentile(&mut ages, 0.99)},
        "display_fps": frames as f64 / elapsed.max(1e-9),
        "machine": machine::machine(), "version": machine::VERSION,
    });
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    write_json(&o.out.join("report.json"), &report)?;
    Ok(report)
}

/// xrEndFrame with one projection layer, its views chained to depth info when depth swapchains
/// exist. Built from the raw structs: the safe builder cannot chain the depth info.
#[allow(clippy::too_many_arguments)]
fn end_frame(
    instance: &xr::Instance,
    session: &xr::Session<xr::Vulkan>,
    space: &xr::Space,
    display_time: xr::Time,
    blend: xr::EnvironmentBlendMode,
    views: &[xr::View],
    eyes: &[Eye],
    (w, h): (u32, u32),
) -> Result<(), XrError> {
    let rect = xr::Rect2Di {
        offset: xr::Offset2Di { x: 0, y: 0 },
        extent: xr::Extent2Di { width: w as i32, height: h as i32 },
    };
    let sub = |sc: &xr::Swapchain<xr::Vulkan>| xr::sys::SwapchainSubImage {
        swapchain: sc.as_raw(),
        image_rect: rect,
        image_array_index: 0,
    };
    let depth: Vec<xr::sys::CompositionLayerDepthInfoKHR> = eyes
        .iter()
        .filter_map(|e| e.depth.as_ref())
        .map(|(sc, _)| xr::sys::CompositionLayerDepthInfoKHR {
            ty: xr::sys::CompositionLayerDepthInfoKHR::TYPE,
            next: std::ptr::null(),
            sub_image: sub(sc),
            min_depth: 0.0,
            max_depth: 1.0,
            near_z: NEAR as f32,
            far_z: FAR as f32,
        })
        .collect();
    let proj_views: Vec<xr::sys::CompositionLayerProjectionView> = (0..2)
        .map(|e| xr::sys::CompositionLayerProjectionView {
            ty: xr::sys::CompositionLayerProjectionView::TYPE,
            next: depth.get(e).map_or(std::ptr::null(), |d| d as *const _ as *const _),
            pose: views[e].pose,
            fov: views[e].fov,
            sub_image: sub(&eyes[e].swapchain),
        })
        .collect();
    let layer = xr::sys::CompositionLayerProjection {
        ty: xr::sys::CompositionLayerProjection::TYPE,
        next: std::ptr::null(),
        layer_flags: xr::CompositionLayerFlags::EMPTY,
        space: space.as_raw(),
        view_count: 2,
        views: proj_views.as_ptr(),
    };
    let layers = [&layer as *const _ as *const xr::sys::CompositionLayerBaseHeader];
    let info = xr::sys::FrameEndInfo {
        ty: xr::sys::FrameEndInfo::TYPE,
        next: std::ptr::null(),
        display_time,
        environment_blend_mode: blend,
        layer_count: 1,
        layers: layers.as_ptr(),
    };
    // SAFETY: every pointer in `info` (layer, views, depth infos) points into locals that live
    // until the call returns; the swapchains and space belong to `session`.
    let r = unsafe { (instance.fp().end_frame)(session.as_raw(), &info) };
    if r.into_raw() < 0 {
        return Err(XrError::Failed(anyhow!("xrEndFrame: {r}")));
    }
    Ok(())
}
