//! Fitting a 1080p frame's depth to its content (`Frame25D::fit_depth_range`, the default
//! `--depth-range content`): 16-bit codes over the box, an eighth of them holes, re-quantized
//! to 8 and to 16 bits over the span they fill. One thread, as each frame is fitted.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use reprojection::{Camera, DepthPrecision, DepthRange, Frame25D, Viewport};

fn fit_depth(c: &mut Criterion) {
    let cam = Camera::orbit(1.0, 20.0, 10.0, 0.0, 2.0, 60.0, Viewport::new(1920, 1080));
    let mut frame = Frame25D::empty(&cam, DepthPrecision::Bits16, DepthRange { near: 0.28, far: 0.95 });
    let mut x = 12345u32;
    for i in 0..frame.pixel_count() {
        x = x.wrapping_mul(1664525).wrapping_add(1013904223);
        frame.depth.set_code(i, if x >> 29 == 0 { 0 } else { 20000 + ((x >> 8) % 20000) as u16 });
    }
    let mut g = c.benchmark_group("fit_depth_range 1920x1080, 16-bit codes over the box");
    for to in [DepthPrecision::Bits8, DepthPrecision::Bits16] {
        g.bench_with_input(BenchmarkId::new("to", to.bits()), &to, |b, &to| {
            b.iter_batched_ref(
                || frame.clone(),
                |f| f.fit_depth_range(Some(to), 0.01),
                criterion::BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, fit_depth);
criterion_main!(benches);
