//! Work distribution (thesis 5.1.2): screen tiles handed out by an atomic counter to worker
//! threads, either rayon's or our own threads pinned to cores. Each tile writes only its own
//! pixels, straight into the frame.

use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicUsize, Ordering};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Scheduler {
    /// Workers are rayon's threads, each pulling tiles from the queue.
    Rayon,
    /// One std thread per worker, pinned to a core, pulling tiles from the queue.
    Pinned,
}

impl std::str::FromStr for Scheduler {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "rayon" => Ok(Scheduler::Rayon),
            "pinned" => Ok(Scheduler::Pinned),
            _ => Err(format!("unknown scheduler '{s}' (expected rayon or pinned)")),
        }
    }
}

/// A rectangle of pixels: columns x0..x1, rows y0..y1.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tile {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}

/// Tile size; a width of the whole image with height 1 gives stripes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TileSize {
    pub w: usize,
    pub h: usize,
}

impl Default for TileSize {
    fn default() -> Self {
        Self { w: 16, h: 16 }
    }
}

/// A plane of depth codes, 8 or 16 bits.
#[derive(Clone, Copy)]
enum DepthPtr {
    U8(*mut u8),
    U16(*mut u16),
}

impl DepthPtr {
    fn of(d: DepthOut<'_>, len: usize) -> Self {
        match d {
            DepthOut::U8(d) => {
                assert_eq!(d.len(), len);
                DepthPtr::U8(d.as_mut_ptr())
            }
            DepthOut::U16(d) => {
                assert_eq!(d.len(), len);
                DepthPtr::U16(d.as_mut_ptr())
            }
        }
    }

    /// SAFETY: `i` lies inside the plane, and no other writer owns pixel `i`.
    #[inline]
    unsafe fn write(self, i: usize, code: u16) {
        match self {
            DepthPtr::U8(p) => *p.add(i) = code as u8,
            DepthPtr::U16(p) => *p.add(i) = code,
        }
    }
}

/// One layer of a multi-layer frame: its color and its segments' front and back codes.
struct LayerPtr {
    color: *mut u8,
    front: DepthPtr,
    back: DepthPtr,
}

/// Frame buffers that tiles write into concurrently.
pub struct TileTarget<'a> {
    color: *mut u8,
    depth: DepthPtr,
    /// Deferred shading's normal codes, or null.
    normals: *mut u32,
    layers: Vec<LayerPtr>,
    width: usize,
    height: usize,
    tile: TileSize,
    next: AtomicUsize,
    count: usize,
    _borrow: std::marker::PhantomData<&'a mut [u8]>,
}

// SAFETY: the raw pointers come from `&mut` slices borrowed for 'a, and each pixel is written by
// exactly one tile (see `next_tile`), so concurrent writers never touch the same bytes.
unsafe impl Send for TileTarget<'_> {}
unsafe impl Sync for TileTarget<'_> {}

pub enum DepthOut<'a> {
    U8(&'a mut [u8]),
    U16(&'a mut [u16]),
}

impl<'a> TileTarget<'a> {
    pub fn new(
        color: &'a mut [u8],
        depth: DepthOut<'a>,
        normals: Option<&'a mut [u32]>,
        width: usize,
        height: usize,
        tile: TileSize,
    ) -> Self {
        assert_eq!(color.len(), width * height * 4);
        let normals = match normals {
            Some(n) => {
                assert_eq!(n.len(), width * height);
                n.as_mut_ptr()
            }
            None => std::ptr::null_mut(),
        };
        let depth = DepthPtr::of(depth, width * height);
        let tile = TileSize { w: tile.w.max(1), h: tile.h.max(1) };
        let count = width.div_ceil(tile.w) * height.div_ceil(tile.h);
        let color = color.as_mut_ptr();
        Self {
            color,
            depth,
            normals,
            layers: Vec::new(),
            width,
            height,
            tile,
            next: AtomicUsize::new(0),
            count,
            _borrow: Default::default(),
        }
    }

    /// Writes multi-layer frames' layers too (each of `width · height` pixels).
    pub fn with_layers(mut self, layers: &'a mut [reprojection::Layer]) -> Self {
        let n = self.width * self.height;
        let plane = |d: &'a mut reprojection::DepthBuffer| match d {
            reprojection::DepthBuffer::U8(v) => DepthPtr::of(DepthOut::U8(v), n),
            reprojection::DepthBuffer::U16(v) => DepthPtr::of(DepthOut::U16(v), n),
        };
        self.layers = layers
            .iter_mut()
            .map(|l| {
                assert_eq!(l.color.len(), n * 4);
                LayerPtr { color: l.color.as_mut_ptr(), front: plane(&mut l.front), back: plane(&mut l.back) }
            })
            .collect();
        self
    }

    /// The layers it writes.
    pub fn layer_count(&self) -> usize {
        self.layers.len()
    }

    /// The next unclaimed tile; every tile is returned exactly once across all threads.
    pub fn next_tile(&self) -> Option<TileWriter<'_>> {
        let i = self.next.fetch_add(1, Ordering::Relaxed);
        if i >= self.count {
            return None;
        }
        let cols = self.width.div_ceil(self.tile.w);
        let (tx, ty) = (i % cols, i / cols);
        let x0 = tx * self.tile.w;
        let y0 = ty * self.tile.h;
        let tile = Tile { x0, y0, x1: (x0 + self.tile.w).min(self.width), y1: (y0 + self.tile.h).min(self.height) };
        Some(TileWriter { target: self, tile })
    }

    pub fn width(&self) -> usize {
        self.width
    }
}

/// Write access to the pixels of one claimed tile.
pub struct TileWriter<'t> {
    target: &'t TileTarget<'t>,
    pub tile: Tile,
}

impl TileWriter<'_> {
    /// Writes pixel (x, y), which must lie in this tile (checked).
    #[inline]
    pub fn put(&mut self, x: usize, y: usize, rgba: [u8; 4], depth_code: u16, normal: u32) {
        let t = self.tile;
        assert!(x >= t.x0 && x < t.x1 && y >= t.y0 && y < t.y1, "pixel outside its tile");
        let i = y * self.target.width + x;
        // SAFETY: i < width·height (the tile lies inside the image), the buffers outlive 'a, and
        // no other writer owns this tile's pixels.
        unsafe {
            std::ptr::copy_nonoverlapping(rgba.as_ptr(), self.target.color.add(i * 4), 4);
            self.target.depth.write(i, depth_code);
            if !self.target.normals.is_null() {
                *self.target.normals.add(i) = normal;
            }
        }
    }

    /// The layers the frame has.
    pub fn layer_count(&self) -> usize {
        self.target.layers.len()
    }

    /// Writes pixel (x, y) of layer `l` (checked: in this tile, and a layer the target has).
    #[inline]
    pub fn put_layer(&mut self, x: usize, y: usize, l: usize, rgba: [u8; 4], front: u16, back: u16) {
        let t = self.tile;
        assert!(x >= t.x0 && x < t.x1 && y >= t.y0 && y < t.y1, "pixel outside its tile");
        let layer = &self.target.layers[l];
        let i = y * self.target.width + x;
        // SAFETY: as in `put`; every layer plane has width·height pixels (`with_layers`).
        unsafe {
            std::ptr::copy_nonoverlapping(rgba.as_ptr(), layer.color.add(i * 4), 4);
            layer.front.write(i, front);
            layer.back.write(i, back);
        }
    }
}

/// An unoptimized build gives every local of the inlined SIMD kernel its own stack slot, and
/// the kernel's frame outgrows a rayon worker's 2 MiB (`tests/tests/layers.rs` overflowed in a
/// debug build; 16 MiB was enough). So debug builds run the workers on threads of their own
/// with this much stack; optimized builds keep rayon's pool.
const DEBUG_WORKER_STACK: usize = 64 << 20;

/// Runs `work` on `threads` workers until the queue is empty.
pub fn run_workers(threads: usize, scheduler: Scheduler, work: impl Fn() + Sync) {
    let threads = threads.max(1);
    let pinned = scheduler == Scheduler::Pinned;
    if !pinned && !cfg!(debug_assertions) {
        return rayon::scope(|s| {
            for _ in 0..threads {
                s.spawn(|_| work());
            }
        });
    }
    let cores = if pinned { core_affinity::get_core_ids().unwrap_or_default() } else { Vec::new() };
    std::thread::scope(|s| {
        for k in 0..threads {
            let core = (!cores.is_empty()).then(|| cores[k % cores.len()]);
            let work = &work;
            let mut b = std::thread::Builder::new().name("voxwarp-tiles".into());
            if cfg!(debug_assertions) {
                b = b.stack_size(DEBUG_WORKER_STACK);
            }
            let spawned = b.spawn_scoped(s, move || {
                if let Some(c) = core {
                    core_affinity::set_for_current(c);
                }
                work()
            });
            // Without this worker the others still drain the queue; with none, run it here.
            if spawned.is_err() && k == 0 {
                work();
            }
        }
    });
}
