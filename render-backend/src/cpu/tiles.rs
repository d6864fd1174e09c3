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

/// Frame buffers that tiles write into concurrently.
pub struct TileTarget<'a> {
    color: *mut u8,
    depth8: *mut u8,
    depth16: *mut u16,
    /// Deferred shading's normal codes, or null.
    normals: *mut u32,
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
        let (depth8, depth16) = match depth {
            DepthOut::U8(d) => {
                assert_eq!(d.len(), width * height);
                (d.as_mut_ptr(), std::ptr::null_mut())
            }
            DepthOut::U16(d) => {
                assert_eq!(d.len(), width * height);
                (std::ptr::null_mut(), d.as_mut_ptr())
            }
        };
        let tile = TileSize { w: tile.w.max(1), h: tile.h.max(1) };
        let count = width.div_ceil(tile.w) * height.div_ceil(tile.h);
        let color = color.as_mut_ptr();
        Self {
            color,
            depth8,
            depth16,
            normals,
            width,
            height,
            tile,
            next: AtomicUsize::new(0),
            count,
            _borrow: Default::default(),
        }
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
            if self.target.depth8.is_null() {
                *self.target.depth16.add(i) = depth_code;
            } else {
                *self.target.depth8.add(i) = depth_code as u8;
            }
            if !self.target.normals.is_null() {
                *self.target.normals.add(i) = normal;
            }
        }
    }
}

/// Runs `work` on `threads` workers until the queue is empty.
pub fn run_workers(threads: usize, scheduler: Scheduler, work: impl Fn() + Sync) {
    let threads = threads.max(1);
    match scheduler {
        Scheduler::Rayon => rayon::scope(|s| {
            for _ in 0..threads {
                s.spawn(|_| work());
            }
        }),
        Scheduler::Pinned => {
            let cores = core_affinity::get_core_ids().unwrap_or_default();
            std::thread::scope(|s| {
                for k in 0..threads {
                    let core = (!cores.is_empty()).then(|| cores[k % cores.len()]);
                    let work = &work;
                    s.spawn(move || {
                        if let Some(c) = core {
                            core_affinity::set_for_current(c);
                        }
                        work()
                    });
                }
            });
        }
    }
}
