//! The reprojector allocates nothing per frame in steady state. A counting allocator sees every
//! allocation in this test binary, which holds only this one test.

use render_backend::builtin;
use render_backend::raycast::Reference;
use render_backend::{RenderSettings, TransferFunction};
use reprojection::reproject::{Method, Reprojector};
use reprojection::{Camera, Viewport};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn steady_state_reprojection_does_not_allocate() {
    let vol = builtin::sphere(32);
    let tf = TransferFunction::from_spec("iso").unwrap();
    let settings = RenderSettings::default();
    let lut = settings.lut(&tf);
    let vp = Viewport::new(128, 96);
    let cam = Camera::orbit(vol.bounding_radius(), 0.0, 0.0, 0.0, 1.0, 45.0, vp);
    let frame = Reference::new(&vol, &lut, &settings).render(&cam).frame;
    let mut rp = Reprojector::new();
    let targets: Vec<Camera> =
        (0..8).map(|k| Camera::orbit(vol.bounding_radius(), k as f64 * 2.0, 1.0, 0.0, 1.0, 45.0, vp)).collect();
    for m in Method::ALL {
        rp.reproject(&frame, &targets[0], m); // warm-up: buffers and the thread pool
    }
    let before = ALLOCS.load(Ordering::SeqCst);
    for t in &targets {
        for m in Method::ALL {
            let img = rp.reproject(&frame, t, m);
            assert!(img.hole_count() < img.hole.len());
        }
    }
    let n = ALLOCS.load(Ordering::SeqCst) - before;
    assert_eq!(n, 0, "{n} allocations in 16 steady-state reprojections");
}
