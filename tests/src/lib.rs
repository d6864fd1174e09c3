//! Helpers shared by the integration tests.

use render_backend::io::brainsmall_path;
use render_backend::tf::{ControlPoint, TransferFunction};
use std::path::PathBuf;

/// The brainsmall MRI, or `None` with a printed reason. Under CI (`CI=true`) a missing file is a
/// failure: the test script installs it.
pub fn brainsmall() -> Option<PathBuf> {
    let p = brainsmall_path();
    if p.exists() {
        return Some(p);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("CI=true but {} is missing: scripts/test.sh installs libvolpack1-dev", p.display());
    }
    eprintln!("SKIP: {} not installed (apt-get install libvolpack1-dev)", p.display());
    None
}

/// A transfer function with the same color and opacity everywhere.
pub fn constant_tf(alpha: f32) -> TransferFunction {
    TransferFunction::new("constant", vec![ControlPoint { x: 0.0, rgba: [1.0, 1.0, 1.0, alpha] }]).unwrap()
}

/// A fresh, empty folder under the system temp dir for one test.
pub fn scratch_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A headless wgpu context, or `None` with a printed reason. Under CI (`CI=true`) a missing
/// adapter is a failure: the test script installs lavapipe (mesa-vulkan-drivers).
pub fn gpu() -> Option<reprojection::gpu::GpuContext> {
    match reprojection::gpu::GpuContext::new() {
        Ok(ctx) => {
            eprintln!("GPU: {}", ctx.describe());
            Some(ctx)
        }
        Err(e) if std::env::var("CI").is_ok_and(|v| v == "true") => panic!("CI=true but {e}"),
        Err(e) => {
            eprintln!("SKIP: {e}");
            None
        }
    }
}
