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
    let rgb: Vec<u8> = rgba.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
    image::save_buffer(path, &rgb, width, height, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Depth as gray: near is bright, holes are black.
pub fn write_depth_png(path: &Path, frame: &Frame25D) -> Result<()> {
    ensure_parent(path)?;
    let gray: Vec<u8> = (0..frame.pixel_count())
        .map(|i| frame.depth.depth(i).map_or(0, |d| (255.0 - d * 230.0).round() as u8))
        .collect();
    image::save_buffer(path, &gray, frame.width, frame.height, image::ExtendedColorType::L8)
        .with_context(|| format!("cannot write {}", path.display()))
}

pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    ensure_parent(path)?;
    std::fs::write(path, serde_json::to_string_pretty(value)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))
}

/// A markdown table: a header row and rows of cells.
pub fn markdown_table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut s = format!("| {} |\n|{}\n", header.join(" | "), "---|".repeat(header.len()));
    for r in rows {
        s.push_str(&format!("| {} |\n", r.join(" | ")));
    }
    s
}

/// The q-quantile of a sample by nearest rank (sorts it); NaN when empty.
pub fn percentile(xs: &mut [f64], q: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_by(f64::total_cmp);
    xs[((q * xs.len() as f64).ceil() as usize).clamp(1, xs.len()) - 1]
}

/// Median and 99th percentile of a sample (nearest rank).
pub fn median_p99(xs: &mut [f64]) -> (f64, f64) {
    (percentile(xs, 0.5), percentile(xs, 0.99))
}

/// Comma-separated list argument.
pub fn split_list(s: &str) -> Vec<String> {
    s.split(',').map(str::trim).filter(|p| !p.is_empty()).map(String::from).collect()
}

/// Writes a serde report as pretty JSON.
pub fn write_serialized<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    ensure_parent(path)?;
    std::fs::write(path, serde_json::to_string_pretty(value)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))
}
