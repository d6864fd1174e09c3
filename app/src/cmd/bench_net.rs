//! `voxwarp bench codec` and `voxwarp bench link`: compression (thesis Tables 6.1–6.5) and
//! frames rendered against frames received under simulated links (thesis Table 6.6).

use super::common::SceneArgs;
use crate::machine;
use crate::output::{markdown_table, median_p99, write_json};
use anyhow::Result;
use net::client::{Client, ClientConfig};
use net::codec;
use net::link::LinkParams;
use net::server::{Server, ServerConfig};
use net::wire::{ColorCodec, DepthCodec, EyeView, RenderRequest};
use render_backend::catalog::VolumeCatalog;
use render_backend::cpu::CpuConfig;
use render_backend::{BackendKind, RenderSettings, Renderer};
use reprojection::{Camera, DepthHeuristic, DepthPrecision, Eye, Frame25D, Viewport};
use serde_json::json;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct CodecArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    #[arg(long, default_value_t = 1920)]
    pub width: u32,
    #[arg(long, default_value_t = 1080)]
    pub height: u32,
    /// Timed repetitions per codec (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// (name, compress, decompress) over one buffer.
/// A codec under test: its name, encoder, decoder (timed), and a check that decoding gives
/// back exactly what was encoded (run once, untimed).
type Codec<'a> =
    (&'static str, Box<dyn Fn() -> Vec<u8> + 'a>, Box<dyn Fn(&[u8]) + 'a>, Box<dyn Fn(&[u8]) -> bool + 'a>);

fn png(bytes: &[u8], w: u32, h: u32, ty: image::ExtendedColorType) -> Vec<u8> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out).write_image(bytes, w, h, ty).expect("in-memory PNG");
    out
}

fn unpng(data: &[u8]) {
    std::hint::black_box(image::load_from_memory_with_format(data, image::ImageFormat::Png).expect("own PNG"));
}

fn unpng_is(data: &[u8], raw: &[u8]) -> bool {
    image::load_from_memory_with_format(data, image::ImageFormat::Png).is_ok_and(|i| match i {
        image::DynamicImage::ImageLuma16(b) => b.as_raw().iter().flat_map(|v| v.to_le_bytes()).eq(raw.iter().copied()),
        i => i.as_bytes() == raw,
    })
}

fn time_ms(reps: usize, f: &dyn Fn()) -> f64 {
    let mut t: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    median_p99(&mut t).0
}

pub fn codec(a: CodecArgs) -> Result<()> {
    let (vol, tf) = a.scene.load()?;
    let vol = Arc::new(vol);
    let r = Renderer::new(vol.clone(), &tf, RenderSettings::default(), BackendKind::Cpu(CpuConfig::default()))?;
    let vp = Viewport::new(a.width, a.height);
    let mut rows = Vec::new();
    let mut runs = Vec::new();
    for (view, dist) in [("far", 2.5), ("default", 1.0), ("near", 0.55)] {
        let f: Frame25D = r.render(&Camera::orbit(vol.bounding_radius(), 30.0, 15.0, 0.0, dist, 45.0, vp))?.frame;
        let (w, h) = (f.width, f.height);
        let depth_raw = codec::encode_depth(&f.depth, w, DepthCodec::Raw);
        let p = f.depth.precision();
        let color_codecs: Vec<Codec> = vec![
            (
                "raw",
                Box::new(|| codec::encode_color(&f.color, w, h, ColorCodec::Raw)),
                Box::new(|d| drop(codec::decode_color(d, w, h, ColorCodec::Raw))),
                Box::new(|d| codec::decode_color(d, w, h, ColorCodec::Raw).is_ok_and(|c| c == f.color)),
            ),
            (
                "snappy",
                Box::new(|| codec::encode_color(&f.color, w, h, ColorCodec::Snappy)),
                Box::new(|d| drop(codec::decode_color(d, w, h, ColorCodec::Snappy))),
                Box::new(|d| codec::decode_color(d, w, h, ColorCodec::Snappy).is_ok_and(|c| c == f.color)),
            ),
            (
                "png",
                Box::new(|| png(&f.color, w, h, image::ExtendedColorType::Rgba8)),
                Box::new(unpng),
                Box::new(|d| unpng_is(d, &f.color)),
            ),
            // Lossy: the check is that the alpha plane is exact; the PSNR column says the rest.
            (
                "jpeg:85",
                Box::new(|| codec::encode_color(&f.color, w, h, ColorCodec::Jpeg(85))),
                Box::new(|d| drop(codec::decode_color(d, w, h, ColorCodec::Jpeg(85)))),
                Box::new(|d| {
                    codec::decode_color(d, w, h, ColorCodec::Jpeg(85))
                        .is_ok_and(|c| c.iter().skip(3).step_by(4).eq(f.color.iter().skip(3).step_by(4)))
                }),
            ),
        ];
        let mut depth_codecs: Vec<Codec> = vec![
            (
                "raw",
                Box::new(|| codec::encode_depth(&f.depth, w, DepthCodec::Raw)),
                Box::new(|d| drop(codec::decode_depth(d, w, h, p, DepthCodec::Raw))),
                Box::new(|d| codec::decode_depth(d, w, h, p, DepthCodec::Raw).is_ok_and(|x| x == f.depth)),
            ),
            (
                "snappy",
                Box::new(|| codec::encode_depth(&f.depth, w, DepthCodec::Snappy)),
                Box::new(|d| drop(codec::decode_depth(d, w, h, p, DepthCodec::Snappy))),
                Box::new(|d| codec::decode_depth(d, w, h, p, DepthCodec::Snappy).is_ok_and(|x| x == f.depth)),
            ),
            (
                "png",
                Box::new(|| {
                    png(
                        &depth_raw,
                        w,
                        h,
                        if p == DepthPrecision::Bits8 {
                            image::ExtendedColorType::L8
                        } else {
                            image::ExtendedColorType::L16
                        },
                    )
                }),
                Box::new(unpng),
                Box::new(|d| unpng_is(d, &depth_raw)),
            ),
            (
                "med+snappy",
                Box::new(|| codec::encode_depth(&f.depth, w, DepthCodec::PredictSnappy)),
                Box::new(|d| drop(codec::decode_depth(d, w, h, p, DepthCodec::PredictSnappy))),
                Box::new(|d| codec::decode_depth(d, w, h, p, DepthCodec::PredictSnappy).is_ok_and(|x| x == f.depth)),
            ),
        ];
        // The 8-bit encoder one pixel at a time, as it was before its lanes: the same stream.
        if let reprojection::DepthBuffer::U8(codes) = &f.depth {
            depth_codecs.push((
                "med+snappy-scalar",
                Box::new(move || codec::encode_depth8_reference(codes, w as usize)),
                Box::new(|d| drop(codec::decode_depth(d, w, h, p, DepthCodec::PredictSnappy))),
                Box::new(|d| codec::decode_depth(d, w, h, p, DepthCodec::PredictSnappy).is_ok_and(|x| x == f.depth)),
            ));
        }
        for (buffer, raw_len, codecs) in
            [("color", f.color.len(), color_codecs), ("depth", depth_raw.len(), depth_codecs)]
        {
            for (name, enc, dec, same) in codecs {
                let data = enc();
                anyhow::ensure!(same(&data), "{view} {buffer}: {name} does not round-trip");
                let c_ms = time_ms(a.reps, &|| drop(std::hint::black_box(enc())));
                let d_ms = time_ms(a.reps, &|| dec(&data));
                let mb = raw_len as f64 / 1e6;
                let ratio = raw_len as f64 / data.len() as f64;
                // Against the lossless colour; none for the lossless codecs.
                let psnr = name.starts_with("jpeg").then(|| {
                    let c = codec::decode_color(&data, w, h, ColorCodec::Jpeg(85)).unwrap_or_default();
                    reprojection::metrics::psnr_masked(&c, &f.color, |_| true)
                });
                rows.push(vec![
                    view.into(),
                    buffer.into(),
                    name.into(),
                    format!("{:.0}", raw_len as f64 / 1e3),
                    format!("{:.0}", data.len() as f64 / 1e3),
                    format!("{ratio:.1}"),
                    format!("{c_ms:.2}"),
                    format!("{d_ms:.2}"),
                    format!("{:.0}", mb / (c_ms * 1e-3)),
                    format!("{:.0}", mb / (d_ms * 1e-3)),
                    psnr.map_or("lossless".into(), |p| format!("{p:.1}")),
                ]);
                runs.push(json!({
                    "codec": name, "buffer": buffer, "view": view, "ratio": ratio,
                    "raw_bytes": raw_len, "compressed_bytes": data.len(),
                    "compress_ms": c_ms, "decompress_ms": d_ms,
                    "compress_mb_per_s": mb / (c_ms * 1e-3), "decompress_mb_per_s": mb / (d_ms * 1e-3),
                    "psnr_db": psnr,
                }));
            }
        }
    }
    println!("## Codecs: {} at {}x{}\n", vol.name, a.width, a.height);
    println!(
        "{}",
        markdown_table(
            &[
                "view",
                "buffer",
                "codec",
                "raw kB",
                "packed kB",
                "ratio",
                "compress ms",
                "decompress ms",
                "compress MB/s",
                "decompress MB/s",
                "PSNR dB"
            ],
            &rows
        )
    );
    if let Some(p) = &a.json {
        write_json(
            p,
            &json!({"runs": runs, "volume": vol.name, "width": a.width, "height": a.height, "machine": machine::machine(), "version": machine::VERSION}),
        )?;
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct LinkArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// One-way latencies in ms, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,50,100,200", value_parser = super::demo::non_negative)]
    pub latencies: Vec<f64>,
    /// Bandwidth caps in Mbit/s, comma-separated; 0 means unlimited.
    #[arg(long, value_delimiter = ',', default_value = "0,1000,100,20", value_parser = super::demo::non_negative)]
    pub bandwidths: Vec<f64>,
    /// Rate control (the client acknowledges pairs, the server renders what the link delivers
    /// and trades quality for --target-fps): on, off, or both, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "on,off")]
    pub rate_control: Vec<super::demo::OnOff>,
    /// Colour on the wire (see `serve --color-codec`).
    #[arg(long, default_value = "jpeg", value_parser = super::common::parse_color_codec)]
    pub color_codec: super::common::ColorArg,
    #[command(flatten)]
    pub rate: super::common::RateArgs,
    /// Jitter as a fraction of the latency.
    #[arg(long, default_value_t = 0.1)]
    pub jitter: f64,
    /// Seconds measured per link.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Per-eye frame size.
    #[arg(long, default_value = "640x360")]
    pub size: String,
    /// Pose updates per second the client sends.
    #[arg(long = "rate", default_value_t = 90.0)]
    pub pose_rate: f64,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// One row of `bench link --json` `runs`.
#[derive(serde::Serialize)]
struct LinkRun {
    latency_ms: f64,
    bandwidth_mbit: Option<f64>,
    jitter: f64,
    rate_control: bool,
    frames_rendered_per_s: f64,
    frames_received_per_s: f64,
    /// Received pairs per second (the same as `frames_received_per_s`).
    pairs_per_s: f64,
    received_per_rendered: f64,
    /// What the link delivered, Mbit/s.
    mbit_used: f64,
    /// Decoded colour of the last pair against a lossless full-resolution render of its pose.
    psnr_db: f64,
    /// Pose to arrival of the pairs shown, ms (p50).
    age_ms_p50: f64,
    /// The server's rate controller at the end (quality, scale, window).
    rate: Option<net::rate::RateSnapshot>,
}

#[derive(serde::Serialize)]
struct LinkReport {
    runs: Vec<LinkRun>,
    volume: String,
    width: u32,
    height: u32,
    color_codec: String,
    max_mbit: Option<f64>,
    target_fps: f64,
    machine: machine::Machine,
    version: &'static str,
}

pub fn stereo_request(ts: u64, radius: f64, yaw: f64, vp: Viewport) -> RenderRequest {
    let eye = |dy: f64, eye: Eye| {
        let c = Camera::orbit(radius, yaw + dy, 15.0, 0.0, 1.0, 45.0, vp);
        EyeView { eye, view: c.view, proj: c.proj, viewport: vp }
    };
    RenderRequest {
        timestamp_ns: ts,
        request: ts,
        eyes: vec![eye(-1.0, Eye::Left), eye(1.0, Eye::Right)],
        heuristic: DepthHeuristic::RelativeThreshold,
        lighting: Default::default(),
        acked: Vec::new(),
        step: None,
    }
}

/// PSNR of a received pair's colour (upsampled, nearest, where the server scaled it down)
/// against a lossless render of the same eyes at the requested size.
fn decoded_psnr(pair: &net::slot::FramePair, reference: &Renderer, vp: Viewport) -> Result<f64> {
    let mut sum_sq = 0.0f64;
    let mut n = 0usize;
    for f in &pair.eyes {
        let truth = reference.render(&Camera { view: f.view, proj: f.proj, viewport: vp })?.frame;
        let (w, h) = (truth.width as usize, truth.height as usize);
        let (fw, fh) = (f.width as usize, f.height as usize);
        for y in 0..h {
            let sy = (y * fh / h).min(fh - 1);
            for x in 0..w {
                let sx = (x * fw / w).min(fw - 1);
                for c in 0..4 {
                    let d = truth.color[(y * w + x) * 4 + c] as f64 - f.color[(sy * fw + sx) * 4 + c] as f64;
                    sum_sq += d * d;
                }
                n += 4;
            }
        }
    }
    let mse = sum_sq / n.max(1) as f64;
    Ok(if mse == 0.0 { f64::INFINITY } else { 10.0 * (255.0f64 * 255.0 / mse).log10() })
}

pub fn link(a: LinkArgs) -> Result<()> {
    let (w, h) = super::common::parse_size(&a.size)?;
    let vp = Viewport::new(w, h);
    let (lat, bw) = (&a.latencies, &a.bandwidths);
    let control: Vec<bool> = a.rate_control.iter().map(|&c| c == super::demo::OnOff::On).collect();
    anyhow::ensure!(
        a.seconds > 0.0 && a.pose_rate > 0.0 && a.pose_rate <= 1000.0,
        "--seconds and --rate must be positive (rate ≤ 1000)"
    );
    let rate = a.rate.config(a.color_codec)?;
    let (vol, tf) = a.scene.load()?;
    let vol = Arc::new(vol);
    let radius = vol.bounding_radius();
    let reference = Renderer::new(vol.clone(), &tf, RenderSettings::default(), BackendKind::Cpu(CpuConfig::default()))?;
    let catalog = Arc::new(VolumeCatalog::new(
        vec![a.scene.volume.clone()],
        None,
        a.scene.tf.clone(),
        RenderSettings::default(),
        BackendKind::Cpu(CpuConfig::default()),
    ));
    let rt = tokio::runtime::Runtime::new()?;
    let mut rows = Vec::new();
    let mut runs = Vec::new();
    rt.block_on(async {
        let cfg = ServerConfig {
            bind: "127.0.0.1:0".parse()?,
            color_codec: a.color_codec.codec,
            rate,
            ..ServerConfig::default()
        };
        let server = Server::start(cfg, catalog).await?;
        for &l in lat {
            for &b in bw {
                for &acks in &control {
                    let params = LinkParams { latency_ms: l, jitter: a.jitter, bandwidth_mbit: (b > 0.0).then_some(b) };
                    let client = Client::spawn(ClientConfig {
                        uplink: params,
                        downlink: params,
                        acks,
                        ..ClientConfig::new(server.local_addr())
                    });
                    let tick = Duration::from_secs_f64(1.0 / a.pose_rate);
                    // Warm up until frames flow and the controller settles, then measure.
                    let warm = Instant::now();
                    let mut k = 0u64;
                    while (client.stats().pairs_received.load(Ordering::Relaxed) < 2
                        || warm.elapsed().as_secs_f64() < 2.0)
                        && warm.elapsed() < Duration::from_secs(20)
                    {
                        k += 1;
                        client.request(stereo_request(client.now_ns(), radius, k as f64 * 0.2, vp));
                        tokio::time::sleep(tick).await;
                    }
                    let counters = || {
                        (
                            server.stats().frames_rendered.load(Ordering::Relaxed),
                            client.stats().pairs_received.load(Ordering::Relaxed),
                            client.stats().bytes_arrived.load(Ordering::Relaxed),
                        )
                    };
                    let ((r0, c0, b0), t0) = (counters(), Instant::now());
                    let mut ages = Vec::new();
                    let mut last_seen = 0u64;
                    while t0.elapsed().as_secs_f64() < a.seconds {
                        k += 1;
                        client.request(stereo_request(client.now_ns(), radius, k as f64 * 0.2, vp));
                        if let Some(p) = client.slot().latest().filter(|p| p.timestamp_ns != last_seen) {
                            last_seen = p.timestamp_ns;
                            ages.push(p.received_ns.saturating_sub(p.timestamp_ns) as f64 / 1e6);
                        }
                        tokio::time::sleep(tick).await;
                    }
                    let secs = t0.elapsed().as_secs_f64();
                    let (r1, c1, b1) = counters();
                    let rendered = (r1 - r0) as f64 / secs;
                    let received = (c1 - c0) as f64 / secs;
                    let mbit_used = (b1 - b0) as f64 * 8.0 / secs / 1e6;
                    let psnr = match client.slot().latest() {
                        Some(p) => {
                            let reference = &reference;
                            tokio::task::block_in_place(|| decoded_psnr(&p, reference, vp))?
                        }
                        None => f64::NAN,
                    };
                    let snap = server.stats().rate.lock().ok().and_then(|s| *s);
                    let age = if ages.is_empty() { f64::NAN } else { median_p99(&mut ages).0 };
                    let level = snap.map_or("-".into(), |s| {
                        format!("{} × {:.2}", s.quality.map_or("lossless".into(), |q| format!("q{q}")), s.scale)
                    });
                    rows.push(vec![
                        format!("{l}"),
                        if b > 0.0 { format!("{b}") } else { "unlimited".into() },
                        if acks { "on" } else { "off" }.into(),
                        format!("{rendered:.1}"),
                        format!("{received:.1}"),
                        format!("{:.2}", received / rendered.max(1e-9)),
                        format!("{mbit_used:.1}"),
                        format!("{psnr:.1}"),
                        format!("{age:.0}"),
                        level,
                    ]);
                    runs.push(LinkRun {
                        latency_ms: l,
                        bandwidth_mbit: (b > 0.0).then_some(b),
                        jitter: a.jitter,
                        rate_control: acks,
                        frames_rendered_per_s: rendered,
                        frames_received_per_s: received,
                        pairs_per_s: received,
                        received_per_rendered: received / rendered.max(1e-9),
                        mbit_used,
                        psnr_db: psnr,
                        age_ms_p50: age,
                        rate: snap,
                    });
                    drop(client);
                    tokio::time::sleep(Duration::from_millis(300)).await;
                }
            }
        }
        server.shutdown().await;
        anyhow::Ok(())
    })?;
    println!(
        "## Link: frames rendered against received ({}, stereo {w}x{h}, {} Hz poses, colour {:?}, target {} pairs/s{})\n",
        vol.name,
        a.pose_rate,
        a.color_codec.codec,
        rate.target_fps,
        rate.max_mbit.map_or(String::new(), |m| format!(", --max-mbit {m}"))
    );
    let header = [
        "latency ms (each way)",
        "bandwidth Mbit/s",
        "rate control",
        "rendered pairs/s",
        "received pairs/s",
        "received/rendered",
        "Mbit/s used",
        "PSNR dB",
        "age ms p50",
        "level at end",
    ];
    println!("{}", markdown_table(&header, &rows));
    if let Some(p) = &a.json {
        let report = LinkReport {
            runs,
            volume: vol.name.clone(),
            width: w,
            height: h,
            color_codec: if a.color_codec.auto { "auto".into() } else { format!("{:?}", a.color_codec.codec) },
            max_mbit: rate.max_mbit,
            target_fps: rate.target_fps,
            machine: machine::machine(),
            version: machine::VERSION,
        };
        crate::output::write_serialized(p, &report)?;
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct ManagerArgs {
    /// In-process servers, one seat each.
    #[arg(long, default_value_t = 2)]
    pub servers: usize,
    /// Seat hand-overs measured: a served client leaves, a queued one takes its seat.
    #[arg(long, default_value_t = 8)]
    pub rounds: usize,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(serde::Serialize)]
struct ManagerReport {
    servers: usize,
    /// Manager connect → first frame pair, per first client (ms).
    first_served_ms: Vec<f64>,
    /// A served client leaves → the next in line has its first pair (ms).
    handover_ms: Vec<f64>,
    handover_ms_p50: f64,
    handover_ms_max: f64,
    machine: machine::Machine,
    version: &'static str,
}

/// `voxwarp bench manager`: how fast the resource manager hands out seats. Servers and the
/// manager run in this process on loopback (no mDNS); the manager polls at its default 250 ms.
pub fn manager(a: ManagerArgs) -> Result<()> {
    anyhow::ensure!(
        (1..=16).contains(&a.servers) && (1..=100).contains(&a.rounds),
        "--servers 1..=16, --rounds 1..=100"
    );
    let vp = Viewport::new(64, 64);
    let catalog = Arc::new(VolumeCatalog::new(
        vec!["builtin:sphere:24".into()],
        None,
        "iso".into(),
        RenderSettings::default(),
        BackendKind::Cpu(CpuConfig::default()),
    ));
    let rt = tokio::runtime::Runtime::new()?;
    let report = rt.block_on(async {
        let mut servers = Vec::new();
        for _ in 0..a.servers {
            let cfg = ServerConfig { bind: "127.0.0.1:0".parse()?, max_clients: 1, ..ServerConfig::default() };
            servers.push(Server::start(cfg, catalog.clone()).await?);
        }
        let mgr = net::manager::Manager::start(net::manager::ManagerConfig {
            bind: "127.0.0.1:0".parse()?,
            servers: servers.iter().map(|s| s.local_addr()).collect(),
            pool: None,
            ..Default::default()
        })
        .await?;
        let endpoint = net::client::Endpoint::Manager { addr: mgr.local_addr(), backend: None };
        let spawn = || Client::spawn(ClientConfig::to(endpoint.clone()));
        let served = |c: &Client| c.stats().pairs_received.load(Ordering::Relaxed) > 0;
        let ask = |cs: &[Client], k: &mut u64| {
            for c in cs {
                *k += 1;
                c.request(stereo_request(c.now_ns(), 0.87, *k as f64, vp));
            }
        };
        // Waits until `done`, asking every 2 ms (the figures' resolution); 60 s guards a hang.
        async fn until(
            cs: &[Client],
            k: &mut u64,
            ask: &dyn Fn(&[Client], &mut u64),
            done: &dyn Fn(&[Client]) -> bool,
        ) -> Result<f64> {
            let t = Instant::now();
            while !done(cs) {
                anyhow::ensure!(t.elapsed() < Duration::from_secs(60), "no hand-over within 60 s");
                ask(cs, k);
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
            Ok(t.elapsed().as_secs_f64() * 1e3)
        }
        let mut k = 0u64;
        let mut first_served_ms = Vec::new();
        let mut clients: Vec<Client> = Vec::new();
        for _ in 0..a.servers {
            clients.push(spawn());
            let n = clients.len();
            first_served_ms.push(until(&clients, &mut k, &ask, &|cs: &[Client]| served(&cs[n - 1])).await?);
        }
        let mut handover_ms = Vec::new();
        for _ in 0..a.rounds {
            // One waits in line, then the oldest served client leaves.
            clients.push(spawn());
            let n = clients.len();
            until(&clients, &mut k, &ask, &|cs: &[Client]| {
                cs[n - 1].stats().queue_position.load(Ordering::Relaxed) == 1
            })
            .await?;
            drop(clients.remove(0));
            handover_ms.push(until(&clients, &mut k, &ask, &|cs: &[Client]| served(&cs[cs.len() - 1])).await?);
        }
        drop(clients);
        for s in servers {
            s.shutdown().await;
        }
        let mut sorted = handover_ms.clone();
        anyhow::Ok(ManagerReport {
            servers: a.servers,
            first_served_ms,
            handover_ms_p50: median_p99(&mut sorted).0,
            handover_ms_max: handover_ms.iter().copied().fold(0.0, f64::max),
            handover_ms,
            machine: machine::machine(),
            version: machine::VERSION,
        })
    })?;
    println!("## Resource manager: seat hand-over ({} one-seat servers, loopback)\n", report.servers);
    let fmt = |v: &[f64]| v.iter().map(|x| format!("{x:.0}")).collect::<Vec<_>>().join(", ");
    let rows = vec![
        vec!["connect → first pair (ms), per server".into(), fmt(&report.first_served_ms)],
        vec!["seat freed → next in line served (ms)".into(), fmt(&report.handover_ms)],
        vec![
            "hand-over p50 / max (ms)".into(),
            format!("{:.0} / {:.0}", report.handover_ms_p50, report.handover_ms_max),
        ],
    ];
    println!("{}", markdown_table(&["", "figures"], &rows));
    if let Some(p) = &a.json {
        crate::output::write_serialized(p, &report)?;
    }
    Ok(())
}
