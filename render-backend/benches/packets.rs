//! Criterion micro-benchmarks of the inner loop: one small frame per SIMD path and filter.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use render_backend::cpu::{CpuConfig, CpuRenderer, SimdPath};
use render_backend::{builtin, Interp, RenderSettings, TransferFunction};
use reprojection::{Camera, Viewport};
use std::sync::Arc;

fn packets(c: &mut Criterion) {
    let vol = Arc::new(builtin::marschner_lobb(64));
    let tf = TransferFunction::from_spec("ramp").unwrap();
    let cam = Camera::orbit(vol.bounding_radius(), 30.0, 20.0, 0.0, 1.0, 45.0, Viewport::new(128, 128));
    let mut g = c.benchmark_group("frame 128x128, marschner-lobb 64^3, 1 thread");
    for path in SimdPath::ALL.into_iter().filter(|p| p.supported()) {
        for interp in [Interp::Nearest, Interp::Trilinear] {
            let settings = RenderSettings { interp, ..RenderSettings::default() };
            let cfg = CpuConfig { simd: path, threads: 1, ..CpuConfig::default() };
            let r = CpuRenderer::new(vol.clone(), &tf, settings, cfg).unwrap();
            g.bench_with_input(BenchmarkId::new(path.name(), format!("{interp:?}")), &cam, |b, cam| {
                b.iter(|| r.render(cam))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, packets);
criterion_main!(benches);
