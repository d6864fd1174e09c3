//! The OpenXR path's FFI, behind safe functions: the loader; XR_KHR_vulkan_enable2 interop (the
//! runtime creates the Vulkan instance and device with the extensions wgpu needs, wgpu wraps
//! them through wgpu-hal); the session on that device; swapchains whose images are wrapped as
//! wgpu textures; and xrEndFrame with depth infos chained to the projection views, which the
//! safe builder cannot express. All the `unsafe` of the OpenXR path is here.

use anyhow::{anyhow, Context, Result};
use ash::vk::{self, Handle};
use openxr as xr;
use reprojection::gpu::GpuContext;
use std::ffi::c_void;

/// wgpu-hal loads 1.2 core entry points (timeline semaphores) where the device has them, and
/// those resolve only when the instance asked for 1.2.
const API_1_2: u32 = vk::make_api_version(0, 1, 2, 0);
const API_1_3: u32 = vk::make_api_version(0, 1, 3, 0);

pub struct XrVulkan {
    pub ctx: GpuContext,
    pub instance: vk::Instance,
    pub physical_device: vk::PhysicalDevice,
    pub device: vk::Device,
    pub queue_family_index: u32,
}

/// Why the runtime would not give us Vulkan, worded for the one-line fallback message.
#[derive(Debug, thiserror::Error)]
pub enum VulkanRefused {
    #[error("the runtime refused Vulkan: {0}")]
    Refused(String),
}

/// Creates the Vulkan instance and device through the runtime and wraps them in wgpu.
pub fn create(instance: &xr::Instance, system: xr::SystemId) -> Result<XrVulkan> {
    let reqs = instance
        .graphics_requirements::<xr::Vulkan>(system)
        .map_err(|e| VulkanRefused::Refused(format!("xrGetVulkanGraphicsRequirements2KHR: {e}")))?;
    let want = xr::Version::new(1, 2, 0);
    if reqs.min_api_version_supported > want || reqs.max_api_version_supported < want {
        return Err(VulkanRefused::Refused(format!(
            "it supports Vulkan {}..{}, voxwarp needs 1.2",
            reqs.min_api_version_supported, reqs.max_api_version_supported
        ))
        .into());
    }
    // wgpu-hal picks the SPIR-V version from the device's Vulkan version (1.6 on a 1.3
    // device), not the instance's: an instance at 1.2 then runs 1.6 modules, which the Vulkan
    // validation layer reports (VUID InconsistentSpirv). So 1.3 where the runtime takes it.
    let api_version = if reqs.max_api_version_supported >= xr::Version::new(1, 3, 0) { API_1_3 } else { API_1_2 };
    // SAFETY: loads the system's Vulkan loader (libvulkan.so.1); its entry points outlive every
    // object made from them because `entry` moves into wgpu-hal's instance below.
    let entry = unsafe { ash::Entry::load() }.context("cannot load the Vulkan loader (libvulkan1)")?;
    let flags = wgpu::InstanceFlags::empty();
    let extensions = wgpu::hal::vulkan::Instance::desired_extensions(&entry, api_version, flags)
        .map_err(|e| anyhow!("Vulkan instance extensions: {e}"))?;
    let ext_ptrs: Vec<*const i8> = extensions.iter().map(|e| e.as_ptr()).collect();
    let app = vk::ApplicationInfo::default().application_name(c"voxwarp").api_version(api_version);
    let create_info = vk::InstanceCreateInfo::default().application_info(&app).enabled_extension_names(&ext_ptrs);
    // SAFETY: the same C function pointer type, spelled by two crates.
    let gipa = unsafe {
        std::mem::transmute::<vk::PFN_vkGetInstanceProcAddr, xr::sys::platform::VkGetInstanceProcAddr>(
            entry.static_fn().get_instance_proc_addr,
        )
    };
    let refused = |call: &str, r: i32| VulkanRefused::Refused(format!("{call}: {:?}", vk::Result::from_raw(r)));
    // SAFETY: `create_info` and everything it points to live until the call returns; the
    // runtime calls back into `gipa`, the loader's own vkGetInstanceProcAddr.
    let raw_instance =
        unsafe { instance.create_vulkan_instance(system, gipa, &create_info as *const _ as *const c_void) }
            .map_err(|e| VulkanRefused::Refused(format!("xrCreateVulkanInstanceKHR: {e}")))?
            .map_err(|r| refused("vkCreateInstance", r))?;
    let vk_instance = vk::Instance::from_raw(raw_instance as u64);
    // SAFETY: the handle was just created from `entry`.
    let ash_instance = unsafe { ash::Instance::load(entry.static_fn(), vk_instance) };
    // SAFETY: the instance was created from `entry` with `extensions` (a superset of wgpu's
    // desired ones) at `api_version`; wgpu-hal takes ownership and destroys it last.
    let hal_instance = unsafe {
        wgpu::hal::vulkan::Instance::from_raw(
            entry,
            ash_instance.clone(),
            api_version,
            0,
            None,
            extensions,
            flags,
            Default::default(),
            false,
            None,
        )
    }
    .map_err(|e| anyhow!("wrapping the runtime's Vulkan instance: {e}"))?;
    // SAFETY: `raw_instance` came from xrCreateVulkanInstanceKHR for this system.
    let raw_pd = unsafe { instance.vulkan_graphics_device(system, raw_instance) }
        .map_err(|e| VulkanRefused::Refused(format!("xrGetVulkanGraphicsDevice2KHR: {e}")))?;
    let physical_device = vk::PhysicalDevice::from_raw(raw_pd as u64);
    let exposed = hal_instance
        .expose_adapter(physical_device)
        .ok_or_else(|| anyhow!("the runtime's Vulkan device cannot run wgpu"))?;
    // SAFETY: a valid physical device of this instance.
    let families = unsafe { ash_instance.get_physical_device_queue_family_properties(physical_device) };
    let queue_family_index = families
        .iter()
        .position(|f| f.queue_flags.contains(vk::QueueFlags::GRAPHICS))
        .ok_or_else(|| anyhow!("the runtime's Vulkan device has no graphics queue"))?
        as u32;
    let features = exposed.features & wgpu::Features::TIMESTAMP_QUERY;
    let limits = exposed.capabilities.limits.clone();
    let dev_exts = exposed.adapter.required_device_extensions(features);
    let dev_ext_ptrs: Vec<*const i8> = dev_exts.iter().map(|e| e.as_ptr()).collect();
    let mut phd_features = exposed.adapter.physical_device_features(&dev_exts, features);
    let priorities = [1.0f32];
    let queue_info =
        [vk::DeviceQueueCreateInfo::default().queue_family_index(queue_family_index).queue_priorities(&priorities)];
    let device_info = phd_features
        .add_to_device_create(vk::DeviceCreateInfo::default().queue_create_infos(&queue_info))
        .enabled_extension_names(&dev_ext_ptrs);
    // SAFETY: as for the instance; `device_info` and its chain live until the call returns.
    let raw_device =
        unsafe { instance.create_vulkan_device(system, gipa, raw_pd, &device_info as *const _ as *const c_void) }
            .map_err(|e| VulkanRefused::Refused(format!("xrCreateVulkanDeviceKHR: {e}")))?
            .map_err(|r| refused("vkCreateDevice", r))?;
    let device = vk::Device::from_raw(raw_device as u64);
    // SAFETY: created from this instance's physical device.
    let ash_device = unsafe { ash::Device::load(ash_instance.fp_v1_0(), device) };
    // SAFETY: the device was created for this adapter with `dev_exts` and `phd_features` on
    // queue family `queue_family_index`, queue 0; wgpu-hal takes ownership.
    let open = unsafe {
        exposed.adapter.device_from_raw(
            ash_device,
            None,
            &dev_exts,
            features,
            &limits,
            &Default::default(),
            queue_family_index,
            0,
        )
    }
    .map_err(|e| anyhow!("wrapping the runtime's Vulkan device: {e}"))?;
    // SAFETY: the adapter and device come from this hal instance.
    let wgpu_instance = unsafe { wgpu::Instance::from_hal::<wgpu::hal::api::Vulkan>(hal_instance) };
    let adapter = unsafe { wgpu_instance.create_adapter_from_hal(exposed) };
    let (device_w, queue) = unsafe {
        adapter.create_device_from_hal(
            open,
            &wgpu::DeviceDescriptor {
                label: Some("voxwarp xr"),
                required_features: features,
                required_limits: limits,
                ..Default::default()
            },
        )
    }
    .context("creating the wgpu device on the runtime's Vulkan device")?;
    Ok(XrVulkan {
        ctx: GpuContext::from_device(adapter, device_w, queue),
        instance: vk_instance,
        physical_device,
        device,
        queue_family_index,
    })
}

/// The system's OpenXR loader (Debian's libopenxr-loader1).
pub fn load_loader() -> Result<xr::Entry, String> {
    // SAFETY: loading runs the loader's initializers; the Khronos loader conforms to the spec.
    unsafe { xr::Entry::load(&()) }.map_err(|e| e.to_string())
}

/// A session on `vk`'s device. The caller drops the session before `vk.ctx` (whose wgpu-hal
/// device owns the Vulkan handles the session uses).
pub fn create_session(
    instance: &xr::Instance,
    system: xr::SystemId,
    vk: &XrVulkan,
) -> xr::Result<(xr::Session<xr::Vulkan>, xr::FrameWaiter, xr::FrameStream<xr::Vulkan>)> {
    // SAFETY: the handles were created through this instance and system (see `create`) and
    // stay alive while `vk.ctx` does, which the caller keeps past the session.
    unsafe {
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
    }
}

/// A swapchain of `info` and its images as wgpu textures of `format` on `ctx`'s device.
pub fn swapchain_textures(
    session: &xr::Session<xr::Vulkan>,
    ctx: &GpuContext,
    info: &xr::SwapchainCreateInfo<xr::Vulkan>,
    format: wgpu::TextureFormat,
    uses: wgpu::TextureUses,
) -> xr::Result<(xr::Swapchain<xr::Vulkan>, Vec<wgpu::Texture>)> {
    let sc = session.create_swapchain(info)?;
    let images = sc
        .enumerate_images()?
        .into_iter()
        // SAFETY: each image belongs to `sc`, made just now from `info` (format, size, one
        // layer, one mip) on `ctx`'s device; the caller keeps `sc` as long as its textures.
        .map(|img| unsafe { wrap_swapchain_image(ctx, img, format, uses, info.width, info.height) })
        .collect();
    Ok((sc, images))
}

/// Wraps one swapchain image as a wgpu texture. The runtime owns the image: the drop callback
/// does nothing.
///
/// # Safety
/// `image` must be a live image of a swapchain made with `format`, `width`×`height`, one layer,
/// one mip, color-attachment usage, on `ctx`'s device, and must outlive the texture.
unsafe fn wrap_swapchain_image(
    ctx: &GpuContext,
    image: u64,
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUses,
    width: u32,
    height: u32,
) -> wgpu::Texture {
    let size = wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
    let hal_desc = wgpu::hal::TextureDescriptor {
        label: Some("xr swapchain image"),
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage,
        memory_flags: wgpu::hal::MemoryFlags::empty(),
        view_formats: vec![],
    };
    let desc = wgpu::TextureDescriptor {
        label: Some("xr swapchain image"),
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
        view_formats: &[],
    };
    // SAFETY: see the function's contract; the no-op callback leaves the image to the runtime.
    unsafe {
        let hal_texture =
            ctx.device.as_hal::<wgpu::hal::api::Vulkan>().expect("an XR context is a Vulkan device").texture_from_raw(
                vk::Image::from_raw(image),
                &hal_desc,
                Some(Box::new(|| {})),
                wgpu::hal::vulkan::TextureMemory::External,
            );
        ctx.device.create_texture_from_hal::<wgpu::hal::api::Vulkan>(
            hal_texture,
            &desc,
            wgpu::TextureUses::UNINITIALIZED,
        )
    }
}

/// xrEndFrame with one projection layer, its views chained to depth info when depth swapchains
/// exist. Built from the raw structs: the safe builder cannot chain the depth info.
#[allow(clippy::too_many_arguments)]
pub fn end_frame(
    instance: &xr::Instance,
    session: &xr::Session<xr::Vulkan>,
    space: &xr::Space,
    display_time: xr::Time,
    blend: xr::EnvironmentBlendMode,
    views: &[xr::View],
    eyes: &[(&xr::Swapchain<xr::Vulkan>, Option<&xr::Swapchain<xr::Vulkan>>)],
    (w, h): (u32, u32),
    (near, far): (f64, f64),
) -> Result<(), xr::sys::Result> {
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
        .filter_map(|(_, d)| *d)
        .map(|sc| xr::sys::CompositionLayerDepthInfoKHR {
            ty: xr::sys::CompositionLayerDepthInfoKHR::TYPE,
            next: std::ptr::null(),
            sub_image: sub(sc),
            min_depth: 0.0,
            max_depth: 1.0,
            near_z: near as f32,
            far_z: far as f32,
        })
        .collect();
    let proj_views: Vec<xr::sys::CompositionLayerProjectionView> = (0..2)
        .map(|e| xr::sys::CompositionLayerProjectionView {
            ty: xr::sys::CompositionLayerProjectionView::TYPE,
            next: depth.get(e).map_or(std::ptr::null(), |d| d as *const _ as *const _),
            pose: views[e].pose,
            fov: views[e].fov,
            sub_image: sub(eyes[e].0),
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
        return Err(r);
    }
    Ok(())
}
