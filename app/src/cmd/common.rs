//! Arguments and set-up shared by the subcommands.

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use render_backend::cpu::{CpuConfig, SimdPath, TileSize};
use render_backend::io::LoadOptions;
use render_backend::{BackendKind, Interp, RenderSettings, TransferFunction, Volume};
use reprojection::{DepthHeuristic, DepthPrecision};

/// Which volume and transfer function.
#[derive(Args, Clone, Debug)]
pub struct SceneArgs {
    /// Volume: a file (.raw + .json sidecar, .nrrd, .nhdr, .nii, .nii.gz, .den), builtin:NAME[:SIZE]
    /// (marschner-lobb, nested-spheres, gradient, sphere, occluder, ct: CT-like u16) or brainsmall.
    #[arg(long, default_value = "builtin:marschner-lobb")]
    pub volume: String,
    /// Transfer function: ramp, gray, iso[:LEVEL], translucent, window (a DICOM volume's own window), window:LO:HI, or a JSON file {"points": [[x, r, g, b, a], …]}.
    #[arg(long, default_value = "ramp")]
    pub tf: String,
    /// Largest voxel payload a loader may allocate, in MiB.
    #[arg(long, default_value_t = 4096)]
    pub max_volume_mb: u64,
}

impl SceneArgs {
    pub fn load(&self) -> Result<(Volume, TransferFunction)> {
        let opts = LoadOptions { max_bytes: self.max_volume_mb.saturating_mul(1 << 20), ..Default::default() };
        let vol = load_with_progress(&self.volume, &opts)?;
        let tf = TransferFunction::for_volume(&self.tf, &vol)?;
        Ok((vol, tf))
    }
}

/// Loads a volume behind a spinner (drawn only when stderr is a terminal).
pub fn load_with_progress(spec: &str, opts: &LoadOptions) -> Result<Volume> {
    let bar = indicatif::ProgressBar::new_spinner().with_message(format!("loading {spec}"));
    bar.enable_steady_tick(std::time::Duration::from_millis(100));
    let vol = render_backend::io::load(spec, opts);
    bar.finish_and_clear();
    let vol = vol?;
    tracing::info!(
        "loaded {} ({:?} {}, {:.1} MB)",
        vol.name,
        vol.dims,
        vol.data.dtype(),
        vol.voxel_bytes() as f64 / 1e6
    );
    Ok(vol)
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum InterpArg {
    Nearest,
    Trilinear,
}

/// How shading estimates the normal (`render_backend::raycast::Gradient`).
#[derive(ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GradientArg {
    /// Central differences, ±1 voxel on each axis (6 samples).
    #[default]
    Central,
    /// The 8 corners of the cube ±1 voxel: smoothed across each axis, so on noisy data the
    /// lit image changes less from view to view (softens detail under two voxels).
    Smooth,
}

impl From<GradientArg> for render_backend::raycast::Gradient {
    fn from(g: GradientArg) -> Self {
        match g {
            GradientArg::Central => Self::Central,
            GradientArg::Smooth => Self::Smooth,
        }
    }
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthBitsArg {
    #[value(name = "8")]
    B8,
    #[value(name = "16")]
    B16,
    Auto,
}

impl DepthBitsArg {
    /// The flag's value, as typed.
    pub fn name(self) -> &'static str {
        match self {
            DepthBitsArg::B8 => "8",
            DepthBitsArg::B16 => "16",
            DepthBitsArg::Auto => "auto",
        }
    }
}

/// `--depth-range`'s default in every command that takes it: the content's range, since the
/// mesh's and the two-frame fill's depth tests are relative distances that do not depend on it
/// (README, "Depth from the content").
pub const DEFAULT_DEPTH_RANGE: &str = "content";

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthRangeArg {
    Box,
    Content,
}

impl DepthRangeArg {
    /// The flag's value, as typed.
    pub fn name(self) -> &'static str {
        match self {
            Self::Box => "box",
            Self::Content => "content",
        }
    }
}

/// How depth is quantized.
#[derive(Args, Clone, Debug)]
pub struct DepthArgs {
    /// Bits per depth sample: 8, 16, or auto (per frame: 8 where neighbouring codes lie within
    /// a ray step of each other over the visible depth range, else 16; implies
    /// --depth-range content).
    #[arg(long, value_enum, default_value = "8")]
    pub depth_bits: DepthBitsArg,
    /// The depth range codes are spread over: the volume's box, or the depths the frame holds.
    #[arg(long, value_enum, default_value = DEFAULT_DEPTH_RANGE)]
    pub depth_range: DepthRangeArg,
    /// Layers per frame (1 to 8, or auto): each a slab of depth holding, per pixel, the ray's
    /// color in it with its front and back depth, warped and composited per layer at the
    /// display. auto keeps, per frame, the layers that carry material (1 for opaque TFs).
    #[arg(long, default_value = "1")]
    pub layers: render_backend::LayerCount,
}

impl DepthArgs {
    pub fn apply(&self, s: RenderSettings) -> RenderSettings {
        RenderSettings {
            depth_precision: if self.depth_bits == DepthBitsArg::B16 {
                DepthPrecision::Bits16
            } else {
                DepthPrecision::Bits8
            },
            depth_bits_auto: self.depth_bits == DepthBitsArg::Auto,
            depth_range: match self.depth_range {
                DepthRangeArg::Box => render_backend::DepthRangeMode::Box,
                DepthRangeArg::Content => render_backend::DepthRangeMode::Content,
            },
            layers: self.layers,
            ..s
        }
    }
}

/// `--heuristic NAME|auto`: auto takes the transfer function's
/// ([`render_backend::TransferFunction::suggested_heuristic`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeuristicArg {
    Auto,
    Fixed(DepthHeuristic),
}

#[derive(Debug, thiserror::Error)]
#[error("{0}, or auto (from the transfer function)")]
pub struct BadHeuristic(reprojection::frame::UnknownHeuristic);

impl std::str::FromStr for HeuristicArg {
    type Err = BadHeuristic;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "auto" {
            return Ok(HeuristicArg::Auto);
        }
        s.parse().map(HeuristicArg::Fixed).map_err(BadHeuristic)
    }
}

impl HeuristicArg {
    /// The heuristic for the transfer function `tf_spec`, and why when auto chose it. A spec
    /// that does not load (a client's file the server reads) falls back to the thesis's.
    pub fn resolve(self, tf_spec: &str) -> (DepthHeuristic, Option<String>) {
        match self {
            HeuristicArg::Fixed(h) => (h, None),
            HeuristicArg::Auto => match render_backend::TransferFunction::from_spec(tf_spec) {
                Ok(tf) => {
                    let (h, why) = tf.suggested_heuristic();
                    (h, Some(why))
                }
                Err(e) => (DepthHeuristic::RelativeThreshold, Some(format!("relative-threshold: {e}"))),
            },
        }
    }
}

/// How rays are cast.
#[derive(Args, Clone, Debug)]
pub struct RayArgs {
    /// Reconstruction filter.
    #[arg(long, value_enum, default_value = "trilinear")]
    pub interp: InterpArg,
    /// Step width in voxels (of the shortest voxel edge); opacities are corrected for it.
    #[arg(long, default_value_t = 1.0)]
    pub step: f32,
    /// Depth heuristic: entry, exit, midpoint, peak, threshold, gradient, relative-threshold,
    /// entry-exit-mean, or auto (from the transfer function: relative-threshold where it is
    /// opaque, midpoint where translucent).
    #[arg(long, default_value = "relative-threshold")]
    pub heuristic: HeuristicArg,
    /// Maximum intensity projection instead of front-to-back compositing.
    #[arg(long)]
    pub mip: bool,
    /// Blinn–Phong shading from the volume's gradient.
    #[arg(long)]
    pub shading: bool,
    /// With --shading: central differences, or smooth (the cube's 8 corners ±1 voxel; steadier
    /// lighting on noisy data such as MRI).
    #[arg(long, value_enum, default_value = "central")]
    pub gradient: GradientArg,
    #[command(flatten)]
    pub depth: DepthArgs,
    /// Accumulated opacity at which a ray stops (front-to-back).
    #[arg(long, default_value_t = 0.99)]
    pub early_termination: f32,
    /// Pre-integrated transfer function (Engel et al. 2001): composite the segments between
    /// samples from a 256² table instead of the samples, so a longer step keeps thin features.
    #[arg(long)]
    pub preintegrated: bool,
}

impl RayArgs {
    pub fn settings(&self) -> Result<RenderSettings> {
        anyhow::ensure!(
            self.step > 0.0 && self.step.is_finite() && self.step <= 64.0,
            "--step {} must be in (0, 64]",
            self.step
        );
        anyhow::ensure!(
            self.early_termination > 0.0 && self.early_termination <= 1.0,
            "--early-termination {} must be in (0, 1]",
            self.early_termination
        );
        let heuristic = match self.heuristic {
            HeuristicArg::Fixed(h) => h,
            // Resolved against the scene's transfer function by the command.
            HeuristicArg::Auto => DepthHeuristic::RelativeThreshold,
        };
        Ok(RenderSettings {
            interp: match self.interp {
                InterpArg::Nearest => Interp::Nearest,
                InterpArg::Trilinear => Interp::Trilinear,
            },
            compositing: if self.mip {
                render_backend::Compositing::Mip
            } else {
                render_backend::Compositing::FrontToBack
            },
            shading: self.shading.then(Default::default),
            gradient: self.gradient.into(),
            step_voxels: self.step,
            heuristic,
            early_termination: self.early_termination,
            preintegrated: self.preintegrated,
            ..self.depth.apply(RenderSettings::default())
        })
    }
}

/// Runs `f` on a rayon pool of `threads` workers (0: one per core), and joins the workers
/// before returning. A dropped rayon pool lets its threads exit on their own; one still tearing
/// down its thread-locals (lavapipe's among them, when `f` used the GPU) while `main` returns
/// and the libraries' destructors run corrupted the heap at exit, about once in a hundred runs.
pub fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> Result<T> {
    let mut workers = Vec::new();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .spawn_handler(|thread| {
            let mut b = std::thread::Builder::new();
            if let Some(name) = thread.name() {
                b = b.name(name.to_owned());
            }
            workers.push(b.spawn(|| thread.run())?);
            Ok(())
        })
        .build()
        .context("cannot start worker threads")?;
    let out = pool.install(f);
    drop(pool);
    for w in workers {
        // A worker's panic already reached `install`'s caller; this only waits for the exit.
        let _ = w.join();
    }
    Ok(out)
}

/// How the ranks of a sort-last job (`--mpi`) composite their bricks' parts.
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Compositing {
    /// Every rank sends its parts of every pixel to rank 0, which asks the bricks what it
    /// still needs (early termination, threshold crossings) and composites alone.
    #[default]
    DirectSend,
    /// Binary swap: each brick finishes its parts first (a chain in visibility order brings it
    /// the opacity in front), then the ranks halve the image pairwise, each folding the half it
    /// keeps, and send their shares to rank 0.
    BinarySwap,
}

impl Compositing {
    // Read by the MPI job only.
    #[cfg_attr(not(feature = "mpi"), allow(dead_code))]
    pub fn name(self) -> &'static str {
        match self {
            Compositing::DirectSend => "direct-send",
            Compositing::BinarySwap => "binary-swap",
        }
    }
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendArg {
    /// The scalar reference ray caster: one ray at a time, the oracle.
    Reference,
    /// SIMD ray packets over a tile queue.
    Cpu,
    /// wgpu compute ray caster (a GPU, or lavapipe where there is none).
    Gpu,
}

/// Which ray caster, and how it spreads work.
#[derive(Args, Clone, Debug)]
pub struct BackendArgs {
    #[arg(long, value_enum, default_value = "cpu")]
    pub backend: BackendArg,
    /// SIMD path of the cpu backend: auto, avx512, avx2, sse41 or scalar.
    #[arg(long, default_value = "auto")]
    pub simd: String,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Tile size WxH of the cpu backend's queue (e.g. 16x16; 1920x1 gives stripes).
    #[arg(long, default_value = "16x16")]
    pub tile: String,
    /// Workers of the cpu backend: rayon, or pinned (own threads pinned to cores).
    #[arg(long, default_value = "rayon")]
    pub scheduler: String,
    /// Turn off empty-space skipping.
    #[arg(long)]
    pub no_skip: bool,
    /// Skip empty space one macro cell at a time only, without the min/max tree's coarse
    /// level (cpu backend; to measure what the tree buys).
    #[arg(long)]
    pub no_skip_tree: bool,
    /// Packet lanes take the tile's next pixel when their ray ends or goes opaque, instead of
    /// idling until the packet's slowest ray ends (cpu backend; the image is the same: the plain
    /// march of one layer refills; pre-integration, layers and MIP keep whole packets).
    #[arg(long)]
    pub lane_refill: bool,
    /// Sample u8 volumes from their voxels alone, without the 2×2×2 neighbourhood words (cpu
    /// backend; 8 bytes a voxel, for volumes of up to 2 Mi voxels; the image is the same; to
    /// measure them).
    #[arg(long)]
    pub no_cubes: bool,
}

impl BackendArgs {
    pub fn kind(&self) -> Result<BackendKind> {
        match self.backend {
            BackendArg::Reference => {
                anyhow::ensure!(self.simd == "auto" || self.simd == "scalar", "--simd applies to the cpu backend");
                Ok(BackendKind::Reference)
            }
            BackendArg::Gpu => {
                anyhow::ensure!(self.simd == "auto", "--simd applies to the cpu backend");
                let ctx = reprojection::gpu::GpuContext::new()?;
                tracing::info!("gpu backend on {}", ctx.describe());
                Ok(BackendKind::Gpu(
                    Box::new(ctx),
                    render_backend::gpu::GpuConfig { empty_space_skipping: !self.no_skip },
                ))
            }
            BackendArg::Cpu => {
                let simd: SimdPath = self.simd.parse().map_err(|e: String| anyhow::anyhow!("--simd: {e}"))?;
                if !simd.supported() {
                    anyhow::bail!("--simd {}: this CPU does not support it", simd.name());
                }
                let (w, h) = parse_size(&self.tile).context("--tile")?;
                Ok(BackendKind::Cpu(CpuConfig {
                    simd,
                    threads: self.threads,
                    tile: TileSize { w: w as usize, h: h as usize },
                    scheduler: self.scheduler.parse().map_err(|e: String| anyhow::anyhow!("--scheduler: {e}"))?,
                    empty_space_skipping: !self.no_skip,
                    skip_tree: !self.no_skip_tree,
                    lane_refill: self.lane_refill,
                    cubes: !self.no_cubes,
                }))
            }
        }
    }
}

/// `WxH`, each 1..=16384.
pub fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s.split_once('x').ok_or_else(|| anyhow::anyhow!("'{s}' is not WxH"))?;
    let (w, h): (u32, u32) = (w.trim().parse().context("width")?, h.trim().parse().context("height")?);
    anyhow::ensure!((1..=16384).contains(&w) && (1..=16384).contains(&h), "size {s} must be 1..=16384 on each side");
    Ok((w, h))
}

/// What a client sends for a transfer-function spec: a preset as it is, and a file's control
/// points inline (the server opens no file for a client, and may not have this one).
pub fn wire_tf(spec: &str) -> Result<String> {
    if spec.ends_with(".json") {
        Ok(TransferFunction::load(std::path::Path::new(spec)).with_context(|| format!("--tf {spec}"))?.to_json())
    } else if spec == "window" {
        // The server resolves it against the volume it renders.
        Ok(spec.to_string())
    } else {
        TransferFunction::from_spec(spec).with_context(|| format!("--tf {spec}"))?;
        Ok(spec.to_string())
    }
}

/// `--color-codec`: a fixed codec, or `auto` (lossless while the link or `--max-mbit` allows,
/// JPEG from quality 85 down when not).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColorArg {
    pub codec: net::wire::ColorCodec,
    pub auto: bool,
}

/// `snap`, `raw`, `jpeg[:Q]` (quality 1..=100, default 85) or `auto`.
pub fn parse_color_codec(s: &str) -> Result<ColorArg, String> {
    use net::wire::ColorCodec;
    let fixed = |codec| Ok(ColorArg { codec, auto: false });
    match s.split_once(':') {
        None if s == "snap" => fixed(ColorCodec::Snappy),
        None if s == "raw" => fixed(ColorCodec::Raw),
        None if s == "jpeg" => fixed(ColorCodec::Jpeg(85)),
        None if s == "auto" => Ok(ColorArg { codec: ColorCodec::Jpeg(85), auto: true }),
        Some(("jpeg", q)) => match q.parse::<u8>() {
            Ok(q) if (1..=100).contains(&q) => fixed(ColorCodec::Jpeg(q)),
            _ => Err(format!("jpeg quality '{q}' must be 1 to 100")),
        },
        _ if s == "h264" => Err("'h264' is not built yet: use snap, raw, jpeg[:Q] or auto".into()),
        _ => Err(format!("unknown color codec '{s}': expected snap, raw, jpeg[:Q] or auto")),
    }
}

/// Rate control on the server (`net::rate`): a bit budget, and the pair rate quality is traded
/// for. The server always renders only what the link delivers to a client that acknowledges.
#[derive(Args, Clone, Debug)]
pub struct RateArgs {
    /// Cap on the bits each session sends, Mbit/s: pairs are paced to it, and JPEG quality, then
    /// the render scale, step down until --target-fps pairs fit.
    #[arg(long)]
    pub max_mbit: Option<f64>,
    /// The pair rate quality is traded for (under --max-mbit, or when the link is the limit).
    #[arg(long, default_value_t = 30.0)]
    pub target_fps: f64,
}

impl RateArgs {
    pub fn config(&self, color: ColorArg) -> Result<net::rate::RateConfig> {
        if let Some(m) = self.max_mbit {
            anyhow::ensure!(m.is_finite() && (0.1..=100_000.0).contains(&m), "--max-mbit {m} must be in [0.1, 100000]");
        }
        anyhow::ensure!(
            self.target_fps.is_finite() && (0.0..=1000.0).contains(&self.target_fps),
            "--target-fps {} must be in [0, 1000] (0: never trade quality)",
            self.target_fps
        );
        Ok(net::rate::RateConfig { max_mbit: self.max_mbit, target_fps: self.target_fps, auto_color: color.auto })
    }
}

/// One orbit view of the volume, and how the evaluation runs.
#[derive(Args, Clone, Debug)]
pub struct OrbitArgs {
    /// View: yaw and pitch in degrees.
    #[arg(long, default_value_t = 30.0, allow_negative_numbers = true)]
    pub yaw: f64,
    #[arg(long, default_value_t = 15.0, allow_negative_numbers = true)]
    pub pitch: f64,
    /// Camera distance as a multiple of the view-all distance.
    #[arg(long, default_value_t = 0.8)]
    pub distance: f64,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long, default_value_t = 4096)]
    pub max_volume_mb: u64,
}

/// Seconds above 0 and at most a day.
pub fn positive_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 86400.0 => Ok(v),
        _ => Err(format!("'{s}' is not a number of seconds above 0 and at most 86400")),
    }
}

/// One item of a list flag that also takes `all` (`--heuristics all`, `--simd all`).
#[derive(Clone, Copy, Debug)]
pub enum OrAll<T> {
    All,
    One(T),
}

impl<T: std::str::FromStr> std::str::FromStr for OrAll<T>
where
    T::Err: std::fmt::Display,
{
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "all" => Ok(Self::All),
            _ => s.parse().map(Self::One).map_err(|e| format!("{e}, or all")),
        }
    }
}

impl<T: Copy + PartialEq> OrAll<T> {
    /// What a list names, in order, each once; `all` is what `every` returns.
    pub fn expand(list: &[Self], every: impl Fn() -> Vec<T>) -> Vec<T> {
        let mut out: Vec<T> = Vec::new();
        for item in list {
            let more = match *item {
                Self::All => every(),
                Self::One(x) => vec![x],
            };
            for x in more {
                if !out.contains(&x) {
                    out.push(x);
                }
            }
        }
        out
    }
}
