//! A scripted OpenXR runtime for CI: a test double, never part of voxwarp.
//!
//! The Khronos loader loads it through `XR_RUNTIME_JSON`. It implements only what voxwarp calls:
//! a head-mounted system with two asymmetric-fov views, XR_KHR_vulkan_enable2 on the first Vulkan
//! device (lavapipe in CI), headless swapchains of plain VkImages, a 90 Hz frame clock and a
//! scripted head motion. It checks what the app submits: every xrEndFrame's projection layer must
//! carry the views' scripted poses and fovs, and the submitted images are read back and measured.
//! At xrDestroyInstance it writes a JSON report to `VOXWARP_XR_REPORT`.
//!
//! Environment: `VOXWARP_XR_SIZE=WxH` (default 160x144), `VOXWARP_XR_DEPTH=0` hides
//! XR_KHR_composition_layer_depth, `VOXWARP_XR_VULKAN=0` refuses Vulkan, `VOXWARP_XR_LOSS_AFTER=N`
//! loses the session (LOSS_PENDING) after N frames, `VOXWARP_XR_INVALID_VIEWS=A-B` locates views
//! without the valid flags (and with NaN poses) for frames A to B, `VOXWARP_XR_NO_EXITING=1`
//! never sends EXITING after xrEndSession, `VOXWARP_XR_HEAD=still` holds the head at the
//! origin, and `VOXWARP_XR_HANDS=simple|touch` connects scripted controllers (see [`input`]).

#![allow(clippy::missing_safety_doc)]

use ash::vk::{self, Handle};
use openxr_sys as xr;
use std::collections::VecDeque;
use std::ffi::{c_char, CStr};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use xr::Handle as _;

mod input;

const PERIOD_NS: i64 = 11_111_111;
const IPD: f32 = 0.064;
const BACKGROUND: [u8; 4] = [0, 0, 0, 0];

/// Each eye's fov, wider to the outside (radians): left, right, up, down.
fn fov(eye: usize) -> xr::Fovf {
    let (outer, inner) = (52f32.to_radians(), 40f32.to_radians());
    let (l, r) = if eye == 0 { (-outer, inner) } else { (-inner, outer) };
    xr::Fovf { angle_left: l, angle_right: r, angle_up: 44f32.to_radians(), angle_down: -49f32.to_radians() }
}

/// The scripted head: a slow sway and a turn, as functions of display time.
fn head(t_ns: i64) -> ([f32; 4], [f32; 3]) {
    if std::env::var("VOXWARP_XR_HEAD").is_ok_and(|v| v == "still") {
        return ([0.0, 0.0, 0.0, 1.0], [0.0; 3]);
    }
    let t = t_ns as f64 * 1e-9;
    let yaw = 8f64.to_radians() * (t * 2.0).sin();
    let (s, c) = ((yaw / 2.0).sin() as f32, (yaw / 2.0).cos() as f32);
    ([0.0, s, 0.0, c], [(0.05 * (t * 1.3).sin()) as f32, (0.02 * (t * 0.7).cos()) as f32, 0.0])
}

/// Pose of eye `eye` at time `t_ns`: the head pose with the eye ±IPD/2 along the head's x.
fn eye_pose(eye: usize, t_ns: i64) -> xr::Posef {
    let (q, p) = head(t_ns);
    let side = if eye == 0 { -0.5 } else { 0.5 } * IPD;
    // Rotate (side, 0, 0) by a yaw-only quaternion (0, s, 0, c): x' = side·(1 − 2s²), z' = −2·side·s·c.
    let (s, c) = (q[1], q[3]);
    let (dx, dz) = (side * (1.0 - 2.0 * s * s), -2.0 * side * s * c);
    xr::Posef {
        orientation: xr::Quaternionf { x: q[0], y: q[1], z: q[2], w: q[3] },
        position: xr::Vector3f { x: p[0] + dx, y: p[1], z: p[2] + dz },
    }
}

struct Image {
    image: vk::Image,
    memory: vk::DeviceMemory,
}

struct Swapchain {
    handle: u64,
    format: vk::Format,
    width: u32,
    height: u32,
    images: Vec<Image>,
    next: usize,
    acquired: VecDeque<usize>,
    released: Option<usize>,
    depth: bool,
}

#[derive(Default)]
struct Report {
    frames_waited: u64,
    /// Frames whose located views were marked not valid (VOXWARP_XR_INVALID_VIEWS).
    invalid_views_sent: u64,
    frames_ended: u64,
    layers: u64,
    views_checked: u64,
    max_position_error: f64,
    max_orientation_error: f64,
    max_fov_error: f64,
    depth_infos: u64,
    coverage: Vec<[f64; 2]>,
    /// Each ended frame's display time, seconds after the first frame's.
    frame_time_s: Vec<f64>,
    /// Mean column of the volume's pixels per eye (−1 where none).
    centroid_x: Vec<[f64; 2]>,
    mean_rgb: Vec<[f64; 3]>,
    states: Vec<String>,
    errors: Vec<String>,
    vulkan_device: String,
}

struct Vk {
    instance: ash::Instance,
    device: Option<ash::Device>,
    physical: vk::PhysicalDevice,
    queue: vk::Queue,
    family: u32,
    pool: vk::CommandPool,
}

struct State {
    start: Instant,
    session: u64,
    next_handle: u64,
    depth_ext: bool,
    vk: Option<Vk>,
    entry_gipa: Option<vk::PFN_vkGetInstanceProcAddr>,
    events: VecDeque<xr::SessionState>,
    swapchains: Vec<Swapchain>,
    next_frame_ns: i64,
    report: Report,
    size: (u32, u32),
    input: input::Input,
    /// The first frame's display time: the origin of the controllers' script.
    origin_ns: Option<i64>,
}

static STATE: Mutex<Option<State>> = Mutex::new(None);

fn with<R>(f: impl FnOnce(&mut State) -> R) -> Option<R> {
    let mut g = STATE.lock().unwrap_or_else(|p| p.into_inner());
    g.as_mut().map(f)
}

impl State {
    fn now_ns(&self) -> i64 {
        1_000_000_000 + self.start.elapsed().as_nanos() as i64
    }

    fn handle(&mut self) -> u64 {
        self.next_handle += 1;
        self.next_handle
    }

    fn push_state(&mut self, s: xr::SessionState) {
        self.report.states.push(format!("{s:?}"));
        self.events.push_back(s);
    }

    fn fail(&mut self, msg: String) {
        eprintln!("xr test runtime: {msg}");
        self.report.errors.push(msg);
    }
}

fn env_on(name: &str) -> bool {
    std::env::var(name).map_or(true, |v| v != "0")
}

unsafe fn write_str(dst: &mut [c_char], s: &str) {
    for (d, b) in dst.iter_mut().zip(s.bytes().chain(std::iter::once(0))) {
        *d = b as c_char;
    }
}

// ---------------------------------------------------------------------------------------------
// Loader interface

#[no_mangle]
pub unsafe extern "system" fn xrNegotiateLoaderRuntimeInterface(
    info: *const xr::NegotiateLoaderInfo,
    request: *mut xr::NegotiateRuntimeRequest,
) -> xr::Result {
    if info.is_null() || request.is_null() {
        return xr::Result::ERROR_INITIALIZATION_FAILED;
    }
    if (*info).min_interface_version > 1 {
        return xr::Result::ERROR_INITIALIZATION_FAILED;
    }
    let r = &mut *request;
    r.runtime_interface_version = 1;
    r.runtime_api_version = xr::CURRENT_API_VERSION;
    r.get_instance_proc_addr = Some(get_instance_proc_addr);
    xr::Result::SUCCESS
}

macro_rules! table {
    ($name:expr, $out:expr; $($s:literal => $f:path),* $(,)?) => {
        match $name {
            $($s => { *$out = Some(std::mem::transmute::<*const (), xr::pfn::VoidFunction>($f as *const ())); xr::Result::SUCCESS })*
            // Bindings load every core function up front: the ones voxwarp never calls get a
            // stub that says so if called (x86-64 and aarch64 callers clean up their own
            // arguments, so the stub's empty signature is harmless).
            n if n.starts_with("xr") => {
                *$out = Some(std::mem::transmute::<*const (), xr::pfn::VoidFunction>(unsupported as *const ()));
                xr::Result::SUCCESS
            }
            _ => { *$out = None; xr::Result::ERROR_FUNCTION_UNSUPPORTED }
        }
    };
}

unsafe extern "system" fn unsupported() -> xr::Result {
    eprintln!("xr test runtime: a function it does not implement was called");
    xr::Result::ERROR_FUNCTION_UNSUPPORTED
}

unsafe extern "system" fn get_instance_proc_addr(
    _instance: xr::Instance,
    name: *const c_char,
    out: *mut Option<xr::pfn::VoidFunction>,
) -> xr::Result {
    if name.is_null() || out.is_null() {
        return xr::Result::ERROR_VALIDATION_FAILURE;
    }
    let name = CStr::from_ptr(name).to_str().unwrap_or("");
    table!(name, out;
        "xrGetInstanceProcAddr" => get_instance_proc_addr,
        "xrEnumerateInstanceExtensionProperties" => enumerate_instance_extension_properties,
        "xrEnumerateApiLayerProperties" => enumerate_api_layer_properties,
        "xrCreateInstance" => create_instance,
        "xrDestroyInstance" => destroy_instance,
        "xrGetInstanceProperties" => get_instance_properties,
        "xrGetSystem" => get_system,
        "xrEnumerateViewConfigurationViews" => enumerate_view_configuration_views,
        "xrEnumerateEnvironmentBlendModes" => enumerate_environment_blend_modes,
        "xrGetVulkanGraphicsRequirements2KHR" => get_vulkan_graphics_requirements2,
        "xrCreateVulkanInstanceKHR" => create_vulkan_instance,
        "xrGetVulkanGraphicsDevice2KHR" => get_vulkan_graphics_device2,
        "xrCreateVulkanDeviceKHR" => create_vulkan_device,
        "xrCreateSession" => create_session,
        "xrDestroySession" => destroy_session,
        "xrCreateReferenceSpace" => create_reference_space,
        "xrDestroySpace" => destroy_space,
        "xrEnumerateSwapchainFormats" => enumerate_swapchain_formats,
        "xrCreateSwapchain" => create_swapchain,
        "xrDestroySwapchain" => destroy_swapchain,
        "xrEnumerateSwapchainImages" => enumerate_swapchain_images,
        "xrAcquireSwapchainImage" => acquire_swapchain_image,
        "xrWaitSwapchainImage" => wait_swapchain_image,
        "xrReleaseSwapchainImage" => release_swapchain_image,
        "xrPollEvent" => poll_event,
        "xrBeginSession" => begin_session,
        "xrEndSession" => end_session,
        "xrRequestExitSession" => request_exit_session,
        "xrWaitFrame" => wait_frame,
        "xrBeginFrame" => begin_frame,
        "xrEndFrame" => end_frame,
        "xrLocateViews" => locate_views,
        "xrStringToPath" => input::string_to_path,
        "xrPathToString" => input::path_to_string,
        "xrCreateActionSet" => input::create_action_set,
        "xrDestroyActionSet" => input::destroy_action_set,
        "xrCreateAction" => input::create_action,
        "xrDestroyAction" => input::destroy_action,
        "xrSuggestInteractionProfileBindings" => input::suggest_bindings,
        "xrAttachSessionActionSets" => input::attach_action_sets,
        "xrSyncActions" => input::sync_actions,
        "xrGetActionStateBoolean" => input::get_boolean,
        "xrGetActionStateFloat" => input::get_float,
        "xrGetActionStateVector2f" => input::get_vector2f,
        "xrGetActionStatePose" => input::get_pose,
        "xrCreateActionSpace" => input::create_action_space,
        "xrLocateSpace" => input::locate_space,
        "xrGetCurrentInteractionProfile" => input::current_interaction_profile,
    )
}

// ---------------------------------------------------------------------------------------------
// Instance and system

unsafe fn fill<T: Copy>(cap: u32, count: *mut u32, out: *mut T, items: &[T]) -> xr::Result {
    *count = items.len() as u32;
    if cap == 0 {
        return xr::Result::SUCCESS;
    }
    if (cap as usize) < items.len() {
        return xr::Result::ERROR_SIZE_INSUFFICIENT;
    }
    for (i, it) in items.iter().enumerate() {
        *out.add(i) = *it;
    }
    xr::Result::SUCCESS
}

unsafe extern "system" fn enumerate_api_layer_properties(
    _cap: u32,
    count: *mut u32,
    _out: *mut xr::ApiLayerProperties,
) -> xr::Result {
    *count = 0;
    xr::Result::SUCCESS
}

fn extensions() -> Vec<(&'static str, u32)> {
    let mut v = vec![];
    if env_on("VOXWARP_XR_VULKAN") {
        v.push(("XR_KHR_vulkan_enable2", 2));
    }
    if env_on("VOXWARP_XR_DEPTH") {
        v.push(("XR_KHR_composition_layer_depth", 6));
    }
    v
}

unsafe extern "system" fn enumerate_instance_extension_properties(
    _layer: *const c_char,
    cap: u32,
    count: *mut u32,
    out: *mut xr::ExtensionProperties,
) -> xr::Result {
    let exts = extensions();
    *count = exts.len() as u32;
    if cap == 0 {
        return xr::Result::SUCCESS;
    }
    if (cap as usize) < exts.len() {
        return xr::Result::ERROR_SIZE_INSUFFICIENT;
    }
    for (i, (name, version)) in exts.iter().enumerate() {
        let p = &mut *out.add(i);
        write_str(&mut p.extension_name, name);
        p.extension_version = *version;
    }
    xr::Result::SUCCESS
}

unsafe extern "system" fn create_instance(info: *const xr::InstanceCreateInfo, out: *mut xr::Instance) -> xr::Result {
    let info = &*info;
    let mut depth_ext = false;
    for i in 0..info.enabled_extension_count as usize {
        let name = CStr::from_ptr(*info.enabled_extension_names.add(i)).to_str().unwrap_or("");
        match name {
            "XR_KHR_vulkan_enable2" if env_on("VOXWARP_XR_VULKAN") => {}
            "XR_KHR_composition_layer_depth" if env_on("VOXWARP_XR_DEPTH") => depth_ext = true,
            _ => return xr::Result::ERROR_EXTENSION_NOT_PRESENT,
        }
    }
    let size = std::env::var("VOXWARP_XR_SIZE")
        .ok()
        .and_then(|s| s.split_once('x').and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?))))
        .unwrap_or((160, 144));
    let mut g = STATE.lock().unwrap_or_else(|p| p.into_inner());
    if g.is_some() {
        return xr::Result::ERROR_LIMIT_REACHED;
    }
    *g = Some(State {
        start: Instant::now(),
        session: 0,
        next_handle: 100,
        depth_ext,
        vk: None,
        entry_gipa: None,
        events: VecDeque::new(),
        swapchains: Vec::new(),
        next_frame_ns: 0,
        report: Report::default(),
        size,
        input: input::Input::default(),
        origin_ns: None,
    });
    *out = xr::Instance::from_raw(1);
    xr::Result::SUCCESS
}

unsafe extern "system" fn destroy_instance(_instance: xr::Instance) -> xr::Result {
    let state = STATE.lock().unwrap_or_else(|p| p.into_inner()).take();
    if let Some(s) = state {
        write_report(&s);
    }
    xr::Result::SUCCESS
}

fn write_report(s: &State) {
    let Ok(path) = std::env::var("VOXWARP_XR_REPORT") else { return };
    let r = &s.report;
    let json = serde_json::json!({
        "frames_waited": r.frames_waited,
        "invalid_views_sent": r.invalid_views_sent,
        "frames_ended": r.frames_ended,
        "layers": r.layers,
        "views_checked": r.views_checked,
        "max_position_error_m": r.max_position_error,
        "max_orientation_error": r.max_orientation_error,
        "max_fov_error_rad": r.max_fov_error,
        "depth_infos": r.depth_infos,
        "depth_extension": s.depth_ext,
        "coverage": r.coverage,
        "frame_time_s": r.frame_time_s,
        "actions_synced": s.input.synced,
        "controller_profile": s.input.bound(),
        "centroid_x": r.centroid_x,
        "mean_rgb": r.mean_rgb,
        "states": r.states,
        "errors": r.errors,
        "vulkan_device": r.vulkan_device,
        "size": [s.size.0, s.size.1],
    });
    let _ = std::fs::write(path, serde_json::to_vec_pretty(&json).unwrap_or_default());
}

unsafe extern "system" fn get_instance_properties(
    _instance: xr::Instance,
    props: *mut xr::InstanceProperties,
) -> xr::Result {
    let p = &mut *props;
    p.runtime_version = xr::Version::new(0, 1, 0);
    write_str(&mut p.runtime_name, "voxwarp scripted test runtime");
    xr::Result::SUCCESS
}

unsafe extern "system" fn get_system(
    _instance: xr::Instance,
    info: *const xr::SystemGetInfo,
    out: *mut xr::SystemId,
) -> xr::Result {
    if (*info).form_factor != xr::FormFactor::HEAD_MOUNTED_DISPLAY {
        return xr::Result::ERROR_FORM_FACTOR_UNSUPPORTED;
    }
    *out = xr::SystemId::from_raw(1);
    xr::Result::SUCCESS
}

unsafe extern "system" fn enumerate_view_configuration_views(
    _instance: xr::Instance,
    _system: xr::SystemId,
    ty: xr::ViewConfigurationType,
    cap: u32,
    count: *mut u32,
    out: *mut xr::ViewConfigurationView,
) -> xr::Result {
    if ty != xr::ViewConfigurationType::PRIMARY_STEREO {
        return xr::Result::ERROR_VIEW_CONFIGURATION_TYPE_UNSUPPORTED;
    }
    let (w, h) = with(|s| s.size).unwrap_or((160, 144));
    let v = xr::ViewConfigurationView {
        ty: xr::ViewConfigurationView::TYPE,
        next: std::ptr::null_mut(),
        recommended_image_rect_width: w,
        max_image_rect_width: w,
        recommended_image_rect_height: h,
        max_image_rect_height: h,
        recommended_swapchain_sample_count: 1,
        max_swapchain_sample_count: 1,
    };
    fill(cap, count, out, &[v, v])
}

unsafe extern "system" fn enumerate_environment_blend_modes(
    _instance: xr::Instance,
    _system: xr::SystemId,
    _ty: xr::ViewConfigurationType,
    cap: u32,
    count: *mut u32,
    out: *mut xr::EnvironmentBlendMode,
) -> xr::Result {
    fill(cap, count, out, &[xr::EnvironmentBlendMode::OPAQUE])
}

// ---------------------------------------------------------------------------------------------
// Vulkan (XR_KHR_vulkan_enable2)

unsafe extern "system" fn get_vulkan_graphics_requirements2(
    _instance: xr::Instance,
    _system: xr::SystemId,
    out: *mut xr::GraphicsRequirementsVulkanKHR,
) -> xr::Result {
    (*out).min_api_version_supported = xr::Version::new(1, 0, 0);
    (*out).max_api_version_supported = xr::Version::new(1, 3, 0);
    xr::Result::SUCCESS
}

unsafe extern "system" fn create_vulkan_instance(
    _instance: xr::Instance,
    info: *const xr::VulkanInstanceCreateInfoKHR,
    out: *mut xr::platform::VkInstance,
    vk_result: *mut xr::platform::VkResult,
) -> xr::Result {
    let info = &*info;
    let Some(gipa) = info.pfn_get_instance_proc_addr else { return xr::Result::ERROR_VALIDATION_FAILURE };
    let gipa: vk::PFN_vkGetInstanceProcAddr = std::mem::transmute(gipa);
    let static_fn = ash::StaticFn { get_instance_proc_addr: gipa };
    let create: Option<vk::PFN_vkCreateInstance> =
        std::mem::transmute(gipa(vk::Instance::null(), c"vkCreateInstance".as_ptr()));
    let Some(create) = create else { return xr::Result::ERROR_RUNTIME_FAILURE };
    let mut raw = vk::Instance::null();
    let r = create(info.vulkan_create_info as *const vk::InstanceCreateInfo, std::ptr::null(), &mut raw);
    *vk_result = r.as_raw();
    if r != vk::Result::SUCCESS {
        return xr::Result::SUCCESS;
    }
    let instance = ash::Instance::load(&static_fn, raw);
    with(|s| {
        s.entry_gipa = Some(gipa);
        s.vk = Some(Vk {
            instance,
            device: None,
            physical: vk::PhysicalDevice::null(),
            queue: vk::Queue::null(),
            family: 0,
            pool: vk::CommandPool::null(),
        });
    });
    *out = raw.as_raw() as _;
    xr::Result::SUCCESS
}

unsafe extern "system" fn get_vulkan_graphics_device2(
    _instance: xr::Instance,
    _info: *const xr::VulkanGraphicsDeviceGetInfoKHR,
    out: *mut xr::platform::VkPhysicalDevice,
) -> xr::Result {
    with(|s| {
        let Some(v) = &mut s.vk else { return xr::Result::ERROR_VALIDATION_FAILURE };
        let Ok(devices) = v.instance.enumerate_physical_devices() else { return xr::Result::ERROR_RUNTIME_FAILURE };
        let Some(&pd) = devices.first() else { return xr::Result::ERROR_RUNTIME_FAILURE };
        v.physical = pd;
        let props = v.instance.get_physical_device_properties(pd);
        s.report.vulkan_device = CStr::from_ptr(props.device_name.as_ptr()).to_string_lossy().into_owned();
        *out = pd.as_raw() as _;
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn create_vulkan_device(
    _instance: xr::Instance,
    info: *const xr::VulkanDeviceCreateInfoKHR,
    out: *mut xr::platform::VkDevice,
    vk_result: *mut xr::platform::VkResult,
) -> xr::Result {
    let info = &*info;
    with(|s| {
        let Some(v) = &mut s.vk else { return xr::Result::ERROR_VALIDATION_FAILURE };
        let pd = vk::PhysicalDevice::from_raw(info.vulkan_physical_device as u64);
        let ci = &*(info.vulkan_create_info as *const vk::DeviceCreateInfo);
        match v.instance.create_device(pd, ci, None) {
            Ok(d) => {
                *vk_result = 0;
                *out = d.handle().as_raw() as _;
                v.device = Some(d);
                xr::Result::SUCCESS
            }
            Err(e) => {
                *vk_result = e.as_raw();
                xr::Result::SUCCESS
            }
        }
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

// ---------------------------------------------------------------------------------------------
// Session lifecycle and spaces

unsafe extern "system" fn create_session(
    _instance: xr::Instance,
    info: *const xr::SessionCreateInfo,
    out: *mut xr::Session,
) -> xr::Result {
    let binding = (*info).next as *const xr::GraphicsBindingVulkanKHR;
    if binding.is_null() || (*binding).ty != xr::GraphicsBindingVulkanKHR::TYPE {
        return xr::Result::ERROR_GRAPHICS_DEVICE_INVALID;
    }
    let b = &*binding;
    with(|s| {
        let Some(v) = &mut s.vk else { return xr::Result::ERROR_GRAPHICS_REQUIREMENTS_CALL_MISSING };
        let Some(d) = &v.device else { return xr::Result::ERROR_GRAPHICS_DEVICE_INVALID };
        if d.handle().as_raw() != b.device as u64 {
            return xr::Result::ERROR_GRAPHICS_DEVICE_INVALID;
        }
        v.family = b.queue_family_index;
        v.queue = d.get_device_queue(b.queue_family_index, b.queue_index);
        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(b.queue_family_index)
            .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER);
        let Ok(pool) = d.create_command_pool(&pool_info, None) else { return xr::Result::ERROR_RUNTIME_FAILURE };
        v.pool = pool;
        s.session = s.handle();
        *out = xr::Session::from_raw(s.session);
        s.push_state(xr::SessionState::IDLE);
        s.push_state(xr::SessionState::READY);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn destroy_session(_session: xr::Session) -> xr::Result {
    with(|s| {
        if let Some(v) = &s.vk {
            if let Some(d) = &v.device {
                let _ = d.device_wait_idle();
                for sc in s.swapchains.drain(..) {
                    for img in sc.images {
                        d.destroy_image(img.image, None);
                        d.free_memory(img.memory, None);
                    }
                }
                d.destroy_command_pool(v.pool, None);
            }
        }
        s.session = 0;
    });
    xr::Result::SUCCESS
}

unsafe extern "system" fn create_reference_space(
    _session: xr::Session,
    _info: *const xr::ReferenceSpaceCreateInfo,
    out: *mut xr::Space,
) -> xr::Result {
    with(|s| {
        *out = xr::Space::from_raw(s.handle());
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn destroy_space(_space: xr::Space) -> xr::Result {
    xr::Result::SUCCESS
}

unsafe extern "system" fn poll_event(_instance: xr::Instance, buffer: *mut xr::EventDataBuffer) -> xr::Result {
    with(|s| match s.events.pop_front() {
        Some(state) => {
            let e = buffer as *mut xr::EventDataSessionStateChanged;
            *e = xr::EventDataSessionStateChanged {
                ty: xr::EventDataSessionStateChanged::TYPE,
                next: std::ptr::null(),
                session: xr::Session::from_raw(s.session),
                state,
                time: xr::Time::from_nanos(s.now_ns()),
            };
            xr::Result::SUCCESS
        }
        None => xr::Result::EVENT_UNAVAILABLE,
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn begin_session(_session: xr::Session, _info: *const xr::SessionBeginInfo) -> xr::Result {
    with(|s| {
        s.push_state(xr::SessionState::SYNCHRONIZED);
        s.push_state(xr::SessionState::VISIBLE);
        s.push_state(xr::SessionState::FOCUSED);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn request_exit_session(_session: xr::Session) -> xr::Result {
    with(|s| {
        s.push_state(xr::SessionState::VISIBLE);
        s.push_state(xr::SessionState::SYNCHRONIZED);
        s.push_state(xr::SessionState::STOPPING);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn end_session(_session: xr::Session) -> xr::Result {
    with(|s| {
        s.push_state(xr::SessionState::IDLE);
        // A runtime that never says EXITING: the app must leave on its own.
        if std::env::var("VOXWARP_XR_NO_EXITING").is_ok_and(|v| v == "1") {
            return xr::Result::SUCCESS;
        }
        s.push_state(xr::SessionState::EXITING);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

// ---------------------------------------------------------------------------------------------
// Swapchains: plain VkImages on the app's device

unsafe extern "system" fn enumerate_swapchain_formats(
    _session: xr::Session,
    cap: u32,
    count: *mut u32,
    out: *mut i64,
) -> xr::Result {
    let mut f = vec![vk::Format::R8G8B8A8_UNORM.as_raw() as i64];
    if with(|s| s.depth_ext).unwrap_or(false) {
        f.push(vk::Format::D32_SFLOAT.as_raw() as i64);
    }
    fill(cap, count, out, &f)
}

unsafe extern "system" fn create_swapchain(
    _session: xr::Session,
    info: *const xr::SwapchainCreateInfo,
    out: *mut xr::Swapchain,
) -> xr::Result {
    let info = &*info;
    let format = vk::Format::from_raw(info.format as i32);
    let depth = format == vk::Format::D32_SFLOAT;
    if format != vk::Format::R8G8B8A8_UNORM && !depth {
        return xr::Result::ERROR_SWAPCHAIN_FORMAT_UNSUPPORTED;
    }
    with(|s| {
        let Some(v) = &s.vk else { return xr::Result::ERROR_RUNTIME_FAILURE };
        let Some(d) = &v.device else { return xr::Result::ERROR_RUNTIME_FAILURE };
        let usage = if depth {
            vk::ImageUsageFlags::DEPTH_STENCIL_ATTACHMENT | vk::ImageUsageFlags::TRANSFER_SRC
        } else {
            vk::ImageUsageFlags::COLOR_ATTACHMENT | vk::ImageUsageFlags::TRANSFER_SRC | vk::ImageUsageFlags::SAMPLED
        };
        let mem_props = v.instance.get_physical_device_memory_properties(v.physical);
        let mut images = Vec::new();
        for _ in 0..3 {
            let ci = vk::ImageCreateInfo::default()
                .image_type(vk::ImageType::TYPE_2D)
                .format(format)
                .extent(vk::Extent3D { width: info.width, height: info.height, depth: 1 })
                .mip_levels(1)
                .array_layers(1)
                .samples(vk::SampleCountFlags::TYPE_1)
                .tiling(vk::ImageTiling::OPTIMAL)
                .usage(usage)
                .initial_layout(vk::ImageLayout::UNDEFINED);
            let Ok(image) = d.create_image(&ci, None) else { return xr::Result::ERROR_RUNTIME_FAILURE };
            let req = d.get_image_memory_requirements(image);
            let Some(ty) = (0..mem_props.memory_type_count).find(|&i| {
                req.memory_type_bits & (1 << i) != 0
                    && mem_props.memory_types[i as usize].property_flags.contains(vk::MemoryPropertyFlags::DEVICE_LOCAL)
            }) else {
                return xr::Result::ERROR_RUNTIME_FAILURE;
            };
            let ai = vk::MemoryAllocateInfo::default().allocation_size(req.size).memory_type_index(ty);
            let Ok(memory) = d.allocate_memory(&ai, None) else { return xr::Result::ERROR_RUNTIME_FAILURE };
            if d.bind_image_memory(image, memory, 0).is_err() {
                return xr::Result::ERROR_RUNTIME_FAILURE;
            }
            images.push(Image { image, memory });
        }
        let handle = s.handle();
        s.swapchains.push(Swapchain {
            handle,
            format,
            width: info.width,
            height: info.height,
            images,
            next: 0,
            acquired: VecDeque::new(),
            released: None,
            depth,
        });
        *out = xr::Swapchain::from_raw(handle);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn destroy_swapchain(sc: xr::Swapchain) -> xr::Result {
    with(|s| {
        let Some(pos) = s.swapchains.iter().position(|x| x.handle == sc.into_raw()) else {
            return xr::Result::ERROR_HANDLE_INVALID;
        };
        let chain = s.swapchains.remove(pos);
        if let Some(d) = s.vk.as_ref().and_then(|v| v.device.as_ref()) {
            let _ = d.device_wait_idle();
            for img in chain.images {
                d.destroy_image(img.image, None);
                d.free_memory(img.memory, None);
            }
        }
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

fn chain(s: &mut State, sc: xr::Swapchain) -> Option<&mut Swapchain> {
    s.swapchains.iter_mut().find(|x| x.handle == sc.into_raw())
}

unsafe extern "system" fn enumerate_swapchain_images(
    sc: xr::Swapchain,
    cap: u32,
    count: *mut u32,
    out: *mut xr::SwapchainImageBaseHeader,
) -> xr::Result {
    with(|s| {
        let Some(c) = chain(s, sc) else { return xr::Result::ERROR_HANDLE_INVALID };
        *count = c.images.len() as u32;
        if cap == 0 {
            return xr::Result::SUCCESS;
        }
        if (cap as usize) < c.images.len() {
            return xr::Result::ERROR_SIZE_INSUFFICIENT;
        }
        let out = out as *mut xr::SwapchainImageVulkanKHR;
        for (i, img) in c.images.iter().enumerate() {
            (*out.add(i)).image = img.image.as_raw();
        }
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn acquire_swapchain_image(
    sc: xr::Swapchain,
    _info: *const xr::SwapchainImageAcquireInfo,
    index: *mut u32,
) -> xr::Result {
    with(|s| {
        let Some(c) = chain(s, sc) else { return xr::Result::ERROR_HANDLE_INVALID };
        let i = c.next;
        c.next = (c.next + 1) % c.images.len();
        c.acquired.push_back(i);
        *index = i as u32;
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn wait_swapchain_image(
    _sc: xr::Swapchain,
    _info: *const xr::SwapchainImageWaitInfo,
) -> xr::Result {
    xr::Result::SUCCESS
}

unsafe extern "system" fn release_swapchain_image(
    sc: xr::Swapchain,
    _info: *const xr::SwapchainImageReleaseInfo,
) -> xr::Result {
    with(|s| {
        let Some(c) = chain(s, sc) else { return xr::Result::ERROR_HANDLE_INVALID };
        match c.acquired.pop_front() {
            Some(i) => {
                c.released = Some(i);
                xr::Result::SUCCESS
            }
            None => xr::Result::ERROR_CALL_ORDER_INVALID,
        }
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

// ---------------------------------------------------------------------------------------------
// Frames and views

unsafe extern "system" fn wait_frame(
    _session: xr::Session,
    _info: *const xr::FrameWaitInfo,
    state: *mut xr::FrameState,
) -> xr::Result {
    // Pace at 90 Hz; the lock is not held while sleeping.
    let Some((now, due)) = with(|s| (s.now_ns(), s.next_frame_ns)) else { return xr::Result::ERROR_HANDLE_INVALID };
    if due > now {
        std::thread::sleep(Duration::from_nanos((due - now) as u64));
    }
    with(|s| {
        let now = s.now_ns();
        s.next_frame_ns = now.max(s.next_frame_ns) + PERIOD_NS;
        s.report.frames_waited += 1;
        let loss_after = std::env::var("VOXWARP_XR_LOSS_AFTER").ok().and_then(|v| v.parse::<u64>().ok());
        if loss_after == Some(s.report.frames_waited) {
            s.push_state(xr::SessionState::LOSS_PENDING);
        }
        let st = &mut *state;
        s.origin_ns.get_or_insert(now + PERIOD_NS);
        st.predicted_display_time = xr::Time::from_nanos(now + PERIOD_NS);
        st.predicted_display_period = xr::Duration::from_nanos(PERIOD_NS);
        st.should_render = xr::TRUE;
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

unsafe extern "system" fn begin_frame(_session: xr::Session, _info: *const xr::FrameBeginInfo) -> xr::Result {
    xr::Result::SUCCESS
}

unsafe extern "system" fn locate_views(
    _session: xr::Session,
    info: *const xr::ViewLocateInfo,
    view_state: *mut xr::ViewState,
    cap: u32,
    count: *mut u32,
    views: *mut xr::View,
) -> xr::Result {
    let t = (*info).display_time.as_nanos();
    // Tracking lost for these frames: no valid flag, and poses an app must not use.
    let frame = with(|s| s.report.frames_waited).unwrap_or(0);
    let lost = std::env::var("VOXWARP_XR_INVALID_VIEWS")
        .ok()
        .and_then(|r| r.split_once('-').and_then(|(a, b)| Some((a.parse::<u64>().ok()?, b.parse::<u64>().ok()?))))
        .is_some_and(|(a, b)| (a..=b).contains(&frame));
    (*view_state).view_state_flags = if lost {
        xr::ViewStateFlags::EMPTY
    } else {
        xr::ViewStateFlags::ORIENTATION_VALID
            | xr::ViewStateFlags::POSITION_VALID
            | xr::ViewStateFlags::ORIENTATION_TRACKED
            | xr::ViewStateFlags::POSITION_TRACKED
    };
    *count = 2;
    if cap == 0 {
        return xr::Result::SUCCESS;
    }
    if cap < 2 {
        return xr::Result::ERROR_SIZE_INSUFFICIENT;
    }
    for e in 0..2 {
        let v = &mut *views.add(e);
        v.pose = eye_pose(e, t);
        v.fov = fov(e);
        if lost {
            v.pose.position.x = f32::NAN;
            v.pose.orientation = xr::Quaternionf { x: 0.0, y: 0.0, z: 0.0, w: 0.0 };
        }
    }
    if lost {
        with(|s| s.report.invalid_views_sent += 1);
    }
    xr::Result::SUCCESS
}

unsafe extern "system" fn end_frame(_session: xr::Session, info: *const xr::FrameEndInfo) -> xr::Result {
    let info = &*info;
    let t = info.display_time.as_nanos();
    with(|s| {
        s.report.frames_ended += 1;
        let origin = s.origin_ns.unwrap_or(t);
        s.report.frame_time_s.push((t - origin) as f64 * 1e-9);
        for l in 0..info.layer_count as usize {
            let base = *info.layers.add(l);
            if (*base).ty != xr::CompositionLayerProjection::TYPE {
                s.fail(format!("layer {l} is {:?}, not a projection layer", (*base).ty));
                continue;
            }
            s.report.layers += 1;
            let layer = &*(base as *const xr::CompositionLayerProjection);
            if layer.view_count != 2 {
                s.fail(format!("projection layer with {} views", layer.view_count));
                continue;
            }
            let (mut cov, mut cx) = ([0.0; 2], [-1.0; 2]);
            for e in 0..2 {
                let v = &*layer.views.add(e);
                check_view(s, e, t, v);
                match read_back(s, v.sub_image.swapchain) {
                    Ok((c, x, rgb)) => {
                        cov[e] = c;
                        cx[e] = x;
                        if e == 0 {
                            s.report.mean_rgb.push(rgb);
                        }
                    }
                    Err(m) => s.fail(m),
                }
                let mut next = v.next as *const xr::BaseInStructure;
                while !next.is_null() {
                    if (*next).ty == xr::CompositionLayerDepthInfoKHR::TYPE {
                        let d = &*(next as *const xr::CompositionLayerDepthInfoKHR);
                        let ok = chain(s, d.sub_image.swapchain).is_some_and(|c| c.depth && c.released.is_some());
                        if ok && d.min_depth == 0.0 && d.max_depth == 1.0 && d.near_z > 0.0 && d.far_z > d.near_z {
                            s.report.depth_infos += 1;
                        } else {
                            s.fail("bad depth info".into());
                        }
                    }
                    next = (*next).next;
                }
            }
            s.report.coverage.push(cov);
            s.report.centroid_x.push(cx);
        }
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

fn check_view(s: &mut State, e: usize, t: i64, v: &xr::CompositionLayerProjectionView) {
    let want = eye_pose(e, t);
    let (p, q) = (v.pose.position, v.pose.orientation);
    let dp = ((p.x - want.position.x).powi(2) + (p.y - want.position.y).powi(2) + (p.z - want.position.z).powi(2))
        .sqrt() as f64;
    // Largest component difference, with q and −q the same rotation.
    let w = want.orientation;
    let diff = |sg: f32| {
        [q.x - sg * w.x, q.y - sg * w.y, q.z - sg * w.z, q.w - sg * w.w].iter().fold(0f64, |m, d| m.max(d.abs() as f64))
    };
    let dq = diff(1.0).min(diff(-1.0));
    let f = fov(e);
    let df = [
        v.fov.angle_left - f.angle_left,
        v.fov.angle_right - f.angle_right,
        v.fov.angle_up - f.angle_up,
        v.fov.angle_down - f.angle_down,
    ]
    .iter()
    .fold(0f64, |m, d| m.max(d.abs() as f64));
    let r = &mut s.report;
    r.views_checked += 1;
    r.max_position_error = r.max_position_error.max(dp);
    r.max_orientation_error = r.max_orientation_error.max(dq);
    r.max_fov_error = r.max_fov_error.max(df);
}

/// Copies the swapchain's last released image to host memory: (share of pixels that are not the
/// background, their mean column, their mean RGB).
unsafe fn read_back(s: &mut State, sc: xr::Swapchain) -> Result<(f64, f64, [f64; 3]), String> {
    let Some(v) = &s.vk else { return Err("no Vulkan".into()) };
    let Some(d) = &v.device else { return Err("no Vulkan device".into()) };
    let Some(c) = s.swapchains.iter().find(|x| x.handle == sc.into_raw()) else {
        return Err("a view names an unknown swapchain".into());
    };
    let Some(i) = c.released else { return Err("a view's swapchain has no released image".into()) };
    if c.format != vk::Format::R8G8B8A8_UNORM {
        return Err("a view's color swapchain is not RGBA8".into());
    }
    let (w, h) = (c.width, c.height);
    let size = (w * h * 4) as u64;
    let mem_props = v.instance.get_physical_device_memory_properties(v.physical);
    let buf = d
        .create_buffer(&vk::BufferCreateInfo::default().size(size).usage(vk::BufferUsageFlags::TRANSFER_DST), None)
        .map_err(|e| e.to_string())?;
    let req = d.get_buffer_memory_requirements(buf);
    let host = vk::MemoryPropertyFlags::HOST_VISIBLE | vk::MemoryPropertyFlags::HOST_COHERENT;
    let ty = (0..mem_props.memory_type_count)
        .find(|&k| {
            req.memory_type_bits & (1 << k) != 0 && mem_props.memory_types[k as usize].property_flags.contains(host)
        })
        .ok_or("no host-visible memory")?;
    let mem = d
        .allocate_memory(&vk::MemoryAllocateInfo::default().allocation_size(req.size).memory_type_index(ty), None)
        .map_err(|e| e.to_string())?;
    d.bind_buffer_memory(buf, mem, 0).map_err(|e| e.to_string())?;
    let cb = d
        .allocate_command_buffers(
            &vk::CommandBufferAllocateInfo::default()
                .command_pool(v.pool)
                .level(vk::CommandBufferLevel::PRIMARY)
                .command_buffer_count(1),
        )
        .map_err(|e| e.to_string())?[0];
    d.begin_command_buffer(cb, &vk::CommandBufferBeginInfo::default()).map_err(|e| e.to_string())?;
    let range =
        vk::ImageSubresourceRange::default().aspect_mask(vk::ImageAspectFlags::COLOR).level_count(1).layer_count(1);
    let image = c.images[i].image;
    let barrier = |from, to, src, dst| {
        vk::ImageMemoryBarrier::default()
            .image(image)
            .subresource_range(range)
            .old_layout(from)
            .new_layout(to)
            .src_access_mask(src)
            .dst_access_mask(dst)
    };
    // The app hands images back in COLOR_ATTACHMENT_OPTIMAL, and gets them back so.
    d.cmd_pipeline_barrier(
        cb,
        vk::PipelineStageFlags::ALL_COMMANDS,
        vk::PipelineStageFlags::TRANSFER,
        vk::DependencyFlags::empty(),
        &[],
        &[],
        &[barrier(
            vk::ImageLayout::COLOR_ATTACHMENT_OPTIMAL,
            vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
            vk::AccessFlags::COLOR_ATTACHMENT_WRITE,
            vk::AccessFlags::TRANSFER_READ,
        )],
    );
    let region = vk::BufferImageCopy::default()
        .image_subresource(
            vk::ImageSubresourceLayers::default().aspect_mask(vk::ImageAspectFlags::COLOR).layer_count(1),
        )
        .image_extent(vk::Extent3D { width: w, height: h, depth: 1 });
    d.cmd_copy_image_to_buffer(cb, image, vk::ImageLayout::TRANSFER_SRC_OPTIMAL, buf, &[region]);
    d.cmd_pipeline_barrier(
        cb,
        vk::PipelineStageFlags::TRANSFER,
        vk::PipelineStageFlags::ALL_COMMANDS,
        vk::DependencyFlags::empty(),
        &[],
        &[],
        &[barrier(
            vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
            vk::ImageLayout::COLOR_ATTACHMENT_OPTIMAL,
            vk::AccessFlags::TRANSFER_READ,
            vk::AccessFlags::COLOR_ATTACHMENT_WRITE,
        )],
    );
    d.end_command_buffer(cb).map_err(|e| e.to_string())?;
    let fence = d.create_fence(&vk::FenceCreateInfo::default(), None).map_err(|e| e.to_string())?;
    let cbs = [cb];
    d.queue_submit(v.queue, &[vk::SubmitInfo::default().command_buffers(&cbs)], fence).map_err(|e| e.to_string())?;
    d.wait_for_fences(&[fence], true, 10_000_000_000).map_err(|e| e.to_string())?;
    let ptr = d.map_memory(mem, 0, size, vk::MemoryMapFlags::empty()).map_err(|e| e.to_string())? as *const u8;
    let px = std::slice::from_raw_parts(ptr, size as usize);
    let (mut n, mut sum, mut xs) = (0usize, [0f64; 3], 0f64);
    for (i, p) in px.chunks_exact(4).enumerate() {
        if p != BACKGROUND {
            n += 1;
            xs += (i % w as usize) as f64;
            for k in 0..3 {
                sum[k] += p[k] as f64;
            }
        }
    }
    d.unmap_memory(mem);
    d.destroy_fence(fence, None);
    d.free_command_buffers(v.pool, &cbs);
    d.destroy_buffer(buf, None);
    d.free_memory(mem, None);
    let cov = n as f64 / (w * h) as f64;
    let cx = if n > 0 { xs / n as f64 } else { -1.0 };
    Ok((cov, cx, sum.map(|x| x / n.max(1) as f64)))
}
