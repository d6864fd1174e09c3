//! PNG plots with plotters. Text needs a TrueType font, loaded once from the usual system places
//! (Debian's fonts-dejavu-core first); without one the plot is drawn without labels, and says so.

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

const FONTS: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/noto/NotoSans-Regular.ttf",
    "/usr/share/fonts/truetype/noto/NotoMono-Regular.ttf",
];

/// The first TrueType font of [`FONTS`] that exists, loaded once.
pub fn system_font() -> Option<&'static [u8]> {
    static FONT: OnceLock<Option<&'static [u8]>> = OnceLock::new();
    *FONT.get_or_init(|| {
        let found = FONTS.iter().find_map(|f| std::fs::read(f).ok());
        if found.is_none() {
            tracing::warn!(
                "no TrueType font found (apt-get install fonts-dejavu-core): plots and the HUD have no text"
            );
        }
        found.map(|b| &*Box::leak(b.into_boxed_slice()))
    })
}

fn font_registered() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        system_font()
            .is_some_and(|bytes| plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok())
    })
}

/// One line per series of (x, y) points.
pub fn lines(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()> {
    let pts = series.iter().flat_map(|(_, p)| p.iter()).filter(|(_, y)| y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if !x0.is_finite() {
        return Err(anyhow!("nothing to plot in {}", path.display()));
    }
    let pad = ((y1 - y0) * 0.1).max(1.0);
    let labels = font_registered();
    // Draw into memory and encode with the image crate (plotters' own encoder pulls a second
    // version of it).
    const SIZE: (u32, u32) = (900, 560);
    let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
        let mut b = ChartBuilder::on(&root);
        b.margin(20);
        if labels {
            b.caption(title, ("sans-serif", 22)).x_label_area_size(40).y_label_area_size(55);
        }
        let mut chart =
            b.build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad)).map_err(|e| anyhow!("{e}"))?;
        let mut mesh = chart.configure_mesh();
        mesh.x_desc(x_label).y_desc(y_label);
        if !labels {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| anyhow!("{e}"))?;
        for (k, (name, p)) in series.iter().enumerate() {
            let color = Palette99::pick(k).to_rgba();
            let p: Vec<(f64, f64)> = p.iter().copied().filter(|(_, y)| y.is_finite()).collect();
            if p.is_empty() {
                continue; // e.g. a heuristic the run left out
            }
            let s = chart.draw_series(LineSeries::new(p.clone(), color.stroke_width(2))).map_err(|e| anyhow!("{e}"))?;
            if labels {
                s.label(name.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            }
            chart
                .draw_series(p.iter().map(|&(x, y)| Circle::new((x, y), 3, color.filled())))
                .map_err(|e| anyhow!("{e}"))?;
        }
        if labels {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| anyhow!("{e}"))?;
        }
        root.present().map_err(|e| anyhow!("cannot draw {}: {e}", path.display()))?;
    }
    image::save_buffer(path, &rgb, SIZE.0, SIZE.1, image::ExtendedColorType::Rgb8)
        .map_err(|e| anyhow!("cannot write {}: {e}", path.display()))
}
