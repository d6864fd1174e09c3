//! `voxwarp bench load`: how long a DICOM series takes to load against the same voxels as one
//! raw file, from a warm page cache (each file is read once before timing).

use crate::machine;
use crate::output::{markdown_table, write_json};
use anyhow::{Context, Result};
use render_backend::io::{self, LoadOptions};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Slices of the generated CT-like series (each --size × --size, 16 bits).
    #[arg(long, default_value_t = 512)]
    pub slices: usize,
    #[arg(long, default_value_t = 512)]
    pub size: usize,
    /// Timed loads per format (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Steps of the generated time series whose step switch is timed (0: none).
    #[arg(long, default_value_t = 16)]
    pub series_steps: usize,
    /// Side of each step of that series (u8).
    #[arg(long, default_value_t = 128)]
    pub series_size: usize,
    /// Where the generated files go (removed afterwards); default a folder under the temp dir.
    #[arg(long)]
    pub dir: Option<PathBuf>,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Serialize)]
struct Run {
    format: &'static str,
    dims: [usize; 3],
    file_bytes: u64,
    ms_median: f64,
    ms_min: f64,
    /// Against the raw file's median.
    ratio_to_raw: f64,
}

/// A time series' step switch where nothing was prefetched: read the step, build its renderer
/// (the empty-space grid included).
#[derive(Serialize)]
struct Switch {
    steps: usize,
    dims: [usize; 3],
    switch_ms_median: f64,
    switch_ms_max: f64,
    /// The same switch with the grid seeded from the step before (as the series renderer
    /// does when that step is built).
    seeded_switch_ms_median: f64,
    /// The share of grid cells a seeded step computed again, mean over steps.
    seeded_cells_fraction: f64,
}

#[derive(Serialize)]
struct Report {
    runs: Vec<Run>,
    series: Option<Switch>,
    machine: machine::Machine,
    version: &'static str,
}

pub fn run(a: Args) -> Result<()> {
    anyhow::ensure!(a.slices >= 2 && a.size >= 2 && a.reps >= 1, "--slices and --size need at least 2, --reps 1");
    let dir = a
        .dir
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("voxwarp-bench-load-{}", std::process::id())));
    let vol = render_backend::builtin::ct_like(a.size, a.slices);
    let series = dir.join("series");
    let raw = dir.join("ct.raw");
    io::save_dicom_series(&vol, &series, -1024.0)?;
    io::save_raw(&vol, &raw)?;
    drop(vol);
    let opts = LoadOptions { max_bytes: u64::MAX / 2, confine: None };
    let mut runs = vec![];
    for (format, path) in [("raw u16", raw.as_path()), ("dicom series", series.as_path())] {
        let file_bytes = bytes_under(path)?;
        // Warms the page cache (and checks the load works).
        let v = io::load_file(path, &opts).with_context(|| path.display().to_string())?;
        let dims = v.dims;
        drop(v);
        let mut ms: Vec<f64> = (0..a.reps)
            .map(|_| {
                let t = Instant::now();
                let v = io::load_file(path, &opts);
                let e = t.elapsed().as_secs_f64() * 1e3;
                drop(std::hint::black_box(v));
                e
            })
            .collect();
        ms.sort_by(f64::total_cmp);
        runs.push(Run { format, dims, file_bytes, ms_median: ms[ms.len() / 2], ms_min: ms[0], ratio_to_raw: 0.0 });
    }
    let raw_ms = runs[0].ms_median;
    for r in &mut runs {
        r.ratio_to_raw = r.ms_median / raw_ms;
    }
    let series = (a.series_steps > 0).then(|| switch_cost(&dir, a.series_steps, a.series_size)).transpose()?;
    let _ = std::fs::remove_dir_all(&dir);
    let rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            vec![
                r.format.into(),
                format!("{}×{}×{}", r.dims[0], r.dims[1], r.dims[2]),
                format!("{}", r.file_bytes >> 20),
                format!("{:.0}", r.ms_median),
                format!("{:.0}", r.ms_min),
                format!("{:.2}", r.ratio_to_raw),
            ]
        })
        .collect();
    print!("{}", markdown_table(&["format", "dims", "MiB on disk", "ms median", "ms min", "× raw"], &rows));
    if let Some(sw) = &series {
        println!(
            "\ntime series {}×{}×{}, {} steps: a step switch (read + renderer with its grid) {:.1} ms median, {:.1} max; \
             with the grid seeded from the step before {:.1} ms median, {:.0} % of the cells computed",
            sw.dims[0],
            sw.dims[1],
            sw.dims[2],
            sw.steps,
            sw.switch_ms_median,
            sw.switch_ms_max,
            sw.seeded_switch_ms_median,
            sw.seeded_cells_fraction * 100.0
        );
    }
    if let Some(p) = &a.json {
        let r = Report { runs, series, machine: machine::machine(), version: machine::VERSION };
        write_json(p, &serde_json::to_value(r)?)?;
    }
    Ok(())
}

fn bytes_under(p: &Path) -> Result<u64> {
    if p.is_file() {
        let side = p.with_extension("json");
        return Ok(p.metadata()?.len() + side.metadata().map(|m| m.len()).unwrap_or(0));
    }
    let mut n = 0;
    for e in std::fs::read_dir(p)? {
        n += e?.metadata()?.len();
    }
    Ok(n)
}

/// Times each step switch of a generated 4D NRRD (a ball growing over the steps), the CPU
/// backend, nothing prefetched.
fn switch_cost(dir: &Path, steps: usize, n: usize) -> Result<Switch> {
    use render_backend::{BackendKind, Renderer, TransferFunction};
    let vols =
        render_backend::builtin::growing_ball(n, (0..steps).map(|k| n as f64 * (0.15 + 0.3 * k as f64 / steps as f64)));
    let path = dir.join("ball.nrrd");
    io::save_nrrd_series(&vols, &path)?;
    drop(vols);
    let opts = LoadOptions::default();
    let series = io::TimeSeries::open(&path, &opts)?.context("a 4D NRRD")?;
    let tf = TransferFunction::from_spec("iso")?;
    let kind = || BackendKind::Cpu(Default::default());
    let (mut ms, mut seeded, mut cells) = (vec![], vec![], vec![]);
    let mut prev: Option<Renderer> = None;
    for k in 0..steps {
        let t = Instant::now();
        let v = std::sync::Arc::new(series.load_step(k)?);
        let r = Renderer::new(v.clone(), &tf, Default::default(), kind())?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        drop(std::hint::black_box(r));
        if let Some(p) = &prev {
            let t = Instant::now();
            let v = std::sync::Arc::new(series.load_step(k)?);
            let r = Renderer::after(v, &tf, Default::default(), kind(), Some(p))?;
            seeded.push(t.elapsed().as_secs_f64() * 1e3);
            cells.push(r.grid_cells_built() as f64 / r.grid().map_or(1, |g| g.cell_count()) as f64);
            prev = Some(r);
        } else {
            prev = Some(Renderer::new(v, &tf, Default::default(), kind())?);
        }
    }
    ms.sort_by(f64::total_cmp);
    seeded.sort_by(f64::total_cmp);
    Ok(Switch {
        steps,
        dims: [n; 3],
        switch_ms_median: ms[ms.len() / 2],
        switch_ms_max: ms[ms.len() - 1],
        seeded_switch_ms_median: seeded.get(seeded.len() / 2).copied().unwrap_or(f64::NAN),
        seeded_cells_fraction: cells.iter().sum::<f64>() / cells.len().max(1) as f64,
    })
}
