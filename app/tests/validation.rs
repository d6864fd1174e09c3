//! The GPU and OpenXR paths under the Khronos validation layers (Debian's
//! vulkan-validationlayers and openxr-layer-corevalidation). They check what the scripted XR
//! runtime and lavapipe do not: the Vulkan usage wgpu makes on our behalf, the image layouts
//! handed between wgpu and the XR runtime, and the order of the session calls. Any reported
//! error fails the test; each run also proves its layer was loaded, or it would prove nothing.
//!
//! This caught a real fault: the XR path created its Vulkan instance at 1.2 while wgpu-hal
//! emitted SPIR-V 1.6 for the 1.3 device (UNASSIGNED-CoreValidation-Shader-InconsistentSpirv).

use std::path::{Path, PathBuf};
use std::process::Command;

fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxwarp-validation-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn present(what: &str, path: &str, package: &str) -> bool {
    if Path::new(path).exists() {
        return true;
    }
    if ci() {
        panic!("CI=true but {path} is missing: scripts/test.sh installs {package}");
    }
    eprintln!("SKIP: no {what} ({path}; apt-get install {package})");
    false
}

const VK_LAYER: &str = "/usr/share/vulkan/explicit_layer.d/VkLayer_khronos_validation.json";
const XR_LAYER: &str = "/usr/share/openxr/1/api_layers/explicit.d/XrApiLayer_core_validation.x86_64-linux-gnu.json";

/// Runs `voxwarp args` under the Vulkan validation layer; returns stdout + stderr.
fn validated(args: &[&str], env: &[(&str, &str)]) -> String {
    let runtime = scratch(&format!("xdg-{}", args[0]));
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_voxwarp"));
    cmd.args(args)
        .env("VK_INSTANCE_LAYERS", "VK_LAYER_KHRONOS_validation")
        .env("VK_LOADER_DEBUG", "layer")
        .env("XDG_RUNTIME_DIR", &runtime)
        // The layer caches the shader modules it has checked (in XDG_CACHE_HOME); a module
        // cached clean by an earlier run would not be checked again.
        .env("XDG_CACHE_HOME", &runtime)
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let o = cmd.output().unwrap();
    let text = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "voxwarp {args:?} failed:\n{text}");
    assert!(
        text.contains("Inserted device layer \"VK_LAYER_KHRONOS_validation\""),
        "the Vulkan validation layer was not loaded for {args:?}:\n{}",
        &text[..text.len().min(4000)]
    );
    let errors: Vec<&str> = text.lines().filter(|l| l.contains("Validation Error")).collect();
    assert!(errors.is_empty(), "voxwarp {args:?}: {} validation errors, first: {}", errors.len(), errors[0]);
    text
}

#[test]
fn gpu_render_serve_and_reprojection_pass_vulkan_validation() {
    if !present("Vulkan validation layer", VK_LAYER, "vulkan-validationlayers") {
        return;
    }
    let dir = scratch("gpu");
    let png = dir.join("c.png");
    validated(
        &["render", "--volume", "builtin:marschner-lobb:48", "--tf", "ramp", "--backend", "gpu", "--width", "96"]
            .into_iter()
            .chain(["--height", "64", "--out", png.to_str().unwrap()])
            .collect::<Vec<_>>(),
        &[],
    );
    validated(
        &[
            "bench",
            "reproject",
            "--backend",
            "gpu",
            "--volume",
            "builtin:sphere:32",
            "--sizes",
            "96x64",
            "--frames",
            "5",
        ],
        &[],
    );
    // A display against an in-process GPU render server.
    let out = dir.join("demo");
    validated(
        &["demo", "--headless", "--backend", "gpu", "--volume", "builtin:sphere:32", "--tf", "iso"]
            .into_iter()
            .chain(["--seconds", "1", "--size", "96x64", "--out", out.to_str().unwrap()])
            .collect::<Vec<_>>(),
        &[],
    );
}

#[test]
fn openxr_session_passes_core_and_vulkan_validation() {
    if !present("OpenXR core validation layer", XR_LAYER, "openxr-layer-corevalidation")
        || !present("Vulkan validation layer", VK_LAYER, "vulkan-validationlayers")
    {
        return;
    }
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_voxwarp"));
    let so = bin.parent().unwrap().join("libvoxwarp_xr_test_runtime.so");
    if !so.exists() {
        assert!(!ci(), "CI=true but {} is missing", so.display());
        eprintln!("SKIP: {} (cargo build --release -p voxwarp-xr-test-runtime)", so.display());
        return;
    }
    let dir = scratch("xr");
    let manifest = dir.join("runtime.json");
    let json = serde_json::json!({"file_format_version": "1.0.0", "runtime": {"name": "scripted", "library_path": so}});
    std::fs::write(&manifest, serde_json::to_vec(&json).unwrap()).unwrap();
    let xr_log = dir.join("xr-validation.txt");
    let out = dir.join("out");
    // 300 frames (3.3 s): the in-process server's first pair came after more than 60 frames
    // (0.7 s) under the validation layers on a 2-core machine, and the session does not wait.
    let text = validated(
        &["demo", "--mode", "openxr", "--no-fallback", "--xr-frames", "300", "--volume", "builtin:marschner-lobb:48"]
            .into_iter()
            .chain(["--tf", "ramp", "--latency", "20", "--out", out.to_str().unwrap()])
            .collect::<Vec<_>>(),
        &[
            ("XR_RUNTIME_JSON", manifest.to_str().unwrap()),
            ("XR_ENABLE_API_LAYERS", "XR_APILAYER_LUNARG_core_validation"),
            ("XR_CORE_VALIDATION_EXPORT_TYPE", "text"),
            ("XR_CORE_VALIDATION_FILE_NAME", xr_log.to_str().unwrap()),
        ],
    );
    assert!(text.contains("Core Validation output type"), "the OpenXR core validation layer was not loaded:\n{text}");
    // The layer writes a line per finding (VUID-… with its severity) to the file, if any.
    let found = std::fs::read_to_string(&xr_log).unwrap_or_default();
    let errors: Vec<&str> = found.lines().filter(|l| l.contains("VUID") || l.contains("Error")).collect();
    assert!(errors.is_empty(), "OpenXR core validation: {}", errors.join("\n"));
    let errors: Vec<&str> = text.lines().filter(|l| l.contains("VUID-")).collect();
    assert!(errors.is_empty(), "OpenXR core validation: {}", errors.join("\n"));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(r["frames_with_pair"].as_u64().unwrap() > 0, "{r}");
}
