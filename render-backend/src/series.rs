//! A time-varying volume as a frame source: each step's renderer (its volume and empty-space
//! grid) is built on first use and kept in a bounded window, and the steps after the one asked
//! for are prefetched on a background thread, so playing forward rarely waits for the disk.

use crate::backend::{BackendKind, Renderer};
use crate::io::TimeSeries;
use crate::raycast::RenderSettings;
use crate::tf::TransferFunction;
use reprojection::{Camera, DepthHeuristic, Frame25D, FrameSource, Lighting};
use std::collections::{HashSet, VecDeque};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

/// Steps kept built: the one shown, and those prefetched after it.
pub const WINDOW: usize = 4;
/// Steps prefetched after the one asked for.
pub const AHEAD: usize = 2;

struct Cache {
    built: VecDeque<(u32, Arc<Renderer>)>,
    building: HashSet<u32>,
    /// The load and build time of every step built, ms, in order.
    switch_ms: Vec<f64>,
    /// Steps whose build failed, and why (a waiter reports it; the next ask retries).
    failed: Vec<(u32, String)>,
    /// Per step built: (step, grid cells computed, grid cells).
    grid_cells: Vec<(u32, usize, usize)>,
    /// The step asked for last: it and the [`AHEAD`] after it are evicted last.
    current: u32,
}

struct Inner {
    series: TimeSeries,
    tf: TransferFunction,
    settings: RenderSettings,
    kind: BackendKind,
    /// Step 0's value range, shared by every step.
    value_range: [f32; 2],
    cache: Mutex<Cache>,
    ready: Condvar,
}

pub struct SeriesRenderer {
    inner: Arc<Inner>,
}

impl SeriesRenderer {
    /// Opens `series`, building step 0 now (so a bad file or transfer function fails here).
    pub fn new(
        series: TimeSeries,
        tf: &TransferFunction,
        settings: RenderSettings,
        kind: BackendKind,
    ) -> Result<Self, String> {
        let first = series.load_step(0).map_err(|e| e.to_string())?;
        let inner = Arc::new(Inner {
            value_range: first.value_range,
            series,
            tf: tf.clone(),
            settings,
            kind,
            cache: Mutex::new(Cache {
                built: VecDeque::new(),
                building: HashSet::new(),
                switch_ms: vec![],
                failed: vec![],
                grid_cells: vec![],
                current: 0,
            }),
            ready: Condvar::new(),
        });
        let t = Instant::now();
        let r = Renderer::new(Arc::new(first), &inner.tf, inner.settings.clone(), inner.kind.clone())
            .map_err(|e| e.to_string())?;
        let mut c = inner.cache.lock().map_err(|_| "poisoned")?;
        c.switch_ms.push(t.elapsed().as_secs_f64() * 1e3);
        c.grid_cells.push((0, r.grid_cells_built(), r.grid().map_or(0, |g| g.cell_count())));
        c.built.push_back((0, Arc::new(r)));
        drop(c);
        Ok(Self { inner })
    }

    pub fn step_count(&self) -> usize {
        self.inner.series.steps
    }

    /// Per step built, in order: (step, empty-space cells computed, cells in the grid).
    pub fn grid_cells(&self) -> Vec<(u32, usize, usize)> {
        self.inner.cache.lock().map(|c| c.grid_cells.clone()).unwrap_or_default()
    }

    /// Load and build time of each step built so far, ms.
    pub fn switch_ms(&self) -> Vec<f64> {
        self.inner.cache.lock().map(|c| c.switch_ms.clone()).unwrap_or_default()
    }

    /// The steps built now, oldest first.
    pub fn built_steps(&self) -> Vec<u32> {
        self.inner.cache.lock().map(|c| c.built.iter().map(|(k, _)| *k).collect()).unwrap_or_default()
    }

    /// Step `k`'s renderer: built, being built (waited for), or built now; then the steps after
    /// it are prefetched.
    pub fn renderer(&self, k: u32) -> Result<Arc<Renderer>, String> {
        let n = self.inner.series.steps as u32;
        if let Ok(mut c) = self.inner.cache.lock() {
            c.current = k % n.max(1);
        }
        let r = self.inner.get(k)?;
        for a in 1..=AHEAD as u32 {
            let next = (k + a) % n;
            if self.inner.claim(next) {
                let inner = self.inner.clone();
                std::thread::Builder::new()
                    .name(format!("prefetch-{next}"))
                    .spawn(move || inner.build(next))
                    .map_err(|e| e.to_string())?;
            }
        }
        Ok(r)
    }
}

impl Inner {
    /// Marks `k` as being built by the caller, unless it is built or being built.
    fn claim(&self, k: u32) -> bool {
        let Ok(mut c) = self.cache.lock() else { return false };
        if c.built.iter().any(|(s, _)| *s == k) || c.building.contains(&k) {
            return false;
        }
        c.building.insert(k)
    }

    fn get(&self, k: u32) -> Result<Arc<Renderer>, String> {
        loop {
            {
                let mut c = self.cache.lock().map_err(|_| "poisoned")?;
                if let Some(i) = c.built.iter().position(|(s, _)| *s == k) {
                    // Most recently used last.
                    let hit = c.built.remove(i).expect("found");
                    let r = hit.1.clone();
                    c.built.push_back(hit);
                    return Ok(r);
                }
                if c.building.contains(&k) {
                    let mut c = self.ready.wait(c).map_err(|_| "poisoned")?;
                    if let Some(i) = c.failed.iter().position(|(s, _)| *s == k) {
                        return Err(c.failed.remove(i).1);
                    }
                    continue;
                }
            }
            if self.claim(k) {
                self.build(k);
                let mut c = self.cache.lock().map_err(|_| "poisoned")?;
                if let Some(i) = c.failed.iter().position(|(s, _)| *s == k) {
                    return Err(c.failed.remove(i).1);
                }
            }
        }
    }

    /// Builds step `k` (claimed by the caller), then evicts beyond [`WINDOW`]: the least
    /// recently used of the steps that are neither the current one nor the [`AHEAD`] after it.
    /// Plain LRU let one prefetch evict its sibling (the step after next pushed out the next),
    /// so playback found the next step missing.
    fn build(&self, k: u32) {
        let t = Instant::now();
        // The step before, where built: its grid seeds this one's (only changed cells are
        // computed again).
        let before = (k + self.series.steps as u32 - 1) % self.series.steps.max(1) as u32;
        let prev = self.cache.lock().ok().and_then(|c| c.built.iter().find(|b| b.0 == before).map(|b| b.1.clone()));
        let made = self.series.load_step(k as usize).map_err(|e| e.to_string()).and_then(|mut v| {
            v.set_value_range(self.value_range);
            Renderer::after(Arc::new(v), &self.tf, self.settings.clone(), self.kind.clone(), prev.as_deref())
                .map_err(|e| e.to_string())
        });
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let Ok(mut c) = self.cache.lock() else { return };
        c.building.remove(&k);
        match made {
            Ok(r) => {
                c.switch_ms.push(ms);
                c.grid_cells.push((k, r.grid_cells_built(), r.grid().map_or(0, |g| g.cell_count())));
                c.built.push_back((k, Arc::new(r)));
                let n = self.series.steps.max(1) as u32;
                let current = c.current;
                let wanted = |s: u32| (s + n - current) % n <= AHEAD as u32;
                while c.built.len() > WINDOW {
                    let i = c.built.iter().position(|(s, _)| !wanted(*s)).unwrap_or(0);
                    c.built.remove(i);
                }
            }
            Err(e) => {
                tracing::error!("time step {k}: {e}");
                c.failed.retain(|(s, _)| *s != k);
                c.failed.push((k, format!("time step {k}: {e}")));
            }
        }
        drop(c);
        self.ready.notify_all();
    }
}

impl FrameSource for SeriesRenderer {
    fn render_frame(&self, camera: &Camera, heuristic: DepthHeuristic, lighting: Lighting) -> Result<Frame25D, String> {
        self.render_step(0, camera, heuristic, lighting)
    }

    fn describe(&self) -> String {
        format!("{} ({} steps) / {}", self.inner.series.name, self.inner.series.steps, self.inner.tf.name)
    }

    fn steps(&self) -> u32 {
        self.inner.series.steps as u32
    }

    fn render_step(
        &self,
        step: u32,
        camera: &Camera,
        heuristic: DepthHeuristic,
        lighting: Lighting,
    ) -> Result<Frame25D, String> {
        self.renderer(step % self.steps().max(1))?.render_frame(camera, heuristic, lighting)
    }
}
