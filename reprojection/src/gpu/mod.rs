//! The wgpu side shared by every GPU path: one adapter/device/queue ([`GpuContext`]), GPU timing
//! with timestamp queries ([`PassTimer`]), read-back, and the GPU reprojector ([`GpuReprojector`]).
//!
//! Headless by default (compute and render into textures); a window or an OpenXR session hands in
//! its own device with [`GpuContext::from_device`].

mod reproject;

pub use reproject::{GpuReprojector, ReprojectTiming};

use std::any::{Any, TypeId};
use std::collections::HashMap;
use std::sync::{mpsc, Arc, Mutex, PoisonError};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("no GPU adapter: {0} (on Linux install mesa-vulkan-drivers for the lavapipe software adapter)")]
    NoAdapter(String),
    #[error("cannot create a device on {adapter}: {msg}")]
    Device { adapter: String, msg: String },
    #[error("GPU read-back failed: {0}")]
    Readback(String),
}

/// One adapter, its device and queue; clones share them, and what [`Self::shared`] built.
#[derive(Clone, Debug)]
pub struct GpuContext {
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    shared: Shared,
}

/// Objects built once per device, one of each type.
#[derive(Clone, Default)]
struct Shared(Arc<Mutex<HashMap<TypeId, Arc<dyn Any + Send + Sync>>>>);

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.0.lock().unwrap_or_else(PoisonError::into_inner).len();
        write!(f, "Shared({n} objects)")
    }
}

impl GpuContext {
    /// A headless context on the best adapter (`WGPU_BACKEND` and `WGPU_ADAPTER_NAME` pick
    /// another). Asks for timestamp queries and 32-bit float filtering where the adapter has them.
    pub fn new() -> Result<Self, GpuError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(wgpu::util::initialize_adapter_from_env_or_default(&instance, None))
            .map_err(|e| GpuError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let wanted = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::FLOAT32_FILTERABLE;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("voxwarp"),
            required_features: adapter.features() & wanted,
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device { adapter: info.name.clone(), msg: e.to_string() })?;
        Ok(Self { adapter, device, queue, info, shared: Shared::default() })
    }

    /// Wraps a device someone else made (a window's, an XR runtime's).
    pub fn from_device(adapter: wgpu::Adapter, device: wgpu::Device, queue: wgpu::Queue) -> Self {
        let info = adapter.get_info();
        Self { adapter, device, queue, info, shared: Shared::default() }
    }

    /// The device's one `T`, made by `make` on first use (a pipeline every renderer on this
    /// device binds the same way). Made under the lock, so two threads never compile it twice;
    /// so `make` must not call `shared` itself (it would wait on its own lock).
    pub fn shared<T: Any + Send + Sync>(&self, make: impl FnOnce(&wgpu::Device) -> T) -> Arc<T> {
        let mut map = self.shared.0.lock().unwrap_or_else(PoisonError::into_inner);
        let any = map.entry(TypeId::of::<T>()).or_insert_with(|| Arc::new(make(&self.device))).clone();
        any.downcast().unwrap_or_else(|_| unreachable!("keyed by its own type"))
    }

    /// "NAME (BACKEND, DEVICE TYPE)", for reports.
    pub fn describe(&self) -> String {
        format!("{} ({:?}, {:?})", self.info.name, self.info.backend, self.info.device_type)
    }

    /// Whether this is a CPU (software) adapter such as lavapipe.
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// A plain 2D texture: one mip, one sample, one layer.
    pub fn texture_2d(
        &self,
        label: &str,
        (w, h): (u32, u32),
        format: wgpu::TextureFormat,
        usage: wgpu::TextureUsages,
    ) -> wgpu::Texture {
        self.device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format,
            usage,
            view_formats: &[],
        })
    }

    pub fn has(&self, f: wgpu::Features) -> bool {
        self.device.features().contains(f)
    }

    /// Blocks until the GPU is idle (bounded: a lost device is an error, not a hang).
    pub fn wait(&self) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: Some(Duration::from_secs(60)) })
            .map(|_| ())
            .map_err(|e| GpuError::Readback(e.to_string()))
    }

    /// Maps a `MAP_READ` buffer and copies its first `len` bytes out.
    pub fn read_buffer(&self, buffer: &wgpu::Buffer, len: u64) -> Result<Vec<u8>, GpuError> {
        let (tx, rx) = mpsc::channel();
        buffer.map_async(wgpu::MapMode::Read, ..len, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv_timeout(Duration::from_secs(5))
            .map_err(|_| GpuError::Readback("the map callback never ran".into()))?
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        let out = buffer.get_mapped_range(..len).map_err(|e| GpuError::Readback(e.to_string()))?.to_vec();
        buffer.unmap();
        Ok(out)
    }

    /// Copies a 2D texture (one layer, one mip) into memory, rows tightly packed.
    pub fn read_texture(
        &self,
        texture: &wgpu::Texture,
        aspect: wgpu::TextureAspect,
        bytes_per_texel: u32,
    ) -> Result<Vec<u8>, GpuError> {
        let (w, h) = (texture.width(), texture.height());
        let row = w * bytes_per_texel;
        let padded = row.div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("voxwarp read-back"),
            size: padded as u64 * h as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo { texture, mip_level: 0, origin: wgpu::Origin3d::ZERO, aspect },
            wgpu::TexelCopyBufferInfo {
                buffer: &buf,
                layout: wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(padded), rows_per_image: Some(h) },
            },
            wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
        );
        self.queue.submit([enc.finish()]);
        let raw = self.read_buffer(&buf, padded as u64 * h as u64)?;
        Ok(raw.chunks(padded as usize).flat_map(|r| &r[..row as usize]).copied().collect())
    }
}

/// GPU time of one pass, from a pair of timestamp queries. `None` where the device has no
/// timestamp queries; callers then report wall time only.
pub struct PassTimer {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    read: wgpu::Buffer,
    period_ns: f64,
}

impl PassTimer {
    pub fn new(ctx: &GpuContext) -> Option<Self> {
        if !ctx.has(wgpu::Features::TIMESTAMP_QUERY) {
            return None;
        }
        let set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("voxwarp pass timer"),
            ty: wgpu::QueryType::Timestamp,
            count: 2,
        });
        let buf = |usage| {
            ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("voxwarp timestamps"),
                size: 16,
                usage,
                mapped_at_creation: false,
            })
        };
        Some(Self {
            set,
            resolve: buf(wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC),
            read: buf(wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ),
            period_ns: ctx.queue.get_timestamp_period() as f64,
        })
    }

    pub fn compute_writes(&self) -> wgpu::ComputePassTimestampWrites<'_> {
        wgpu::ComputePassTimestampWrites {
            query_set: &self.set,
            beginning_of_pass_write_index: Some(0),
            end_of_pass_write_index: Some(1),
        }
    }

    pub fn render_writes(&self) -> wgpu::RenderPassTimestampWrites<'_> {
        wgpu::RenderPassTimestampWrites {
            query_set: &self.set,
            beginning_of_pass_write_index: Some(0),
            end_of_pass_write_index: Some(1),
        }
    }

    /// Records the resolve; call after the timed pass, in the same encoder.
    pub fn resolve(&self, enc: &mut wgpu::CommandEncoder) {
        enc.resolve_query_set(&self.set, 0..2, &self.resolve, 0);
        enc.copy_buffer_to_buffer(&self.resolve, 0, &self.read, 0, 16);
    }

    /// Milliseconds between the two timestamps, once the submission is done.
    pub fn read_ms(&self, ctx: &GpuContext) -> Result<f64, GpuError> {
        let raw = ctx.read_buffer(&self.read, 16)?;
        let t: [u64; 2] = bytemuck::pod_read_unaligned(&raw);
        Ok(t[1].saturating_sub(t[0]) as f64 * self.period_ns * 1e-6)
    }
}
