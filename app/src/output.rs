//! Writing frames and reports.

use anyhow::{Context, Result};
use reprojection::Frame25D;
use std::path::Path;

fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    Ok(())
}

/// Writes premultiplied RGBA8 as an opaque RGB PNG over black.
pub fn write_rgba_png(path: &Path, width: u32, height: u32, rgba: &[u8]) -> Result<()> {
    ensure_parent(path)?;
    let rgb: Vec<u8> = rgba
        .chunks_exact(4)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    image::save_buffer(path, &rgb, width, height, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Depth as gray: near is bright, holes are black.
pub fn write_depth_png(path: &Path, frame: &Frame25D) -> Result<()> {
    ensure_parent(path)?;
    let gray: Vec<u8> = (0..frame.pixel_count())
        .map(|i| {
            frame
                .depth
                .depth(i)
                .map_or(0, |d| (255.0 - d * 230.0).round() as u8)
        })
        .collect();
    image::save_buffer(
        path,
        &gray,
        frame.width,
        frame.height,
        image::ExtendedColorType::L8,
    )
    .with_context(|| format!("cannot write {}", path.display()))
}

pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    ensure_parent(path)?;
    std::fs::write(path, serde_json::to_string_pretty(value)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))
}
