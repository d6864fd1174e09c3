//! `voxwarp serve --mpi` under `mpirun -n N`: rank 0 is the render server clients see, and
//! every frame it is asked for is rendered by all ranks, each its brick, and composited on
//! rank 0 (the protocol of the module above). Clients see one server; nothing changes for them.
//!
//! Rank 0 tells the others what to do in [`Command`]s: build a client's transfer function,
//! render a frame, forget a transfer function. A rank silent past `--rank-timeout` fails the
//! job: the frame's session, and every later one, gets that reason as an error, and rank 0
//! stays up to say so. When mpirun stops the job (a rank died under its defaults, or Ctrl-C),
//! rank 0 tells its clients before it goes.

use super::swap::swap_frame;
use super::{from_root, root_frame, send, worker_frame, worker_refuse, Bricked, Phases, ROOT};
use crate::cmd::common::Compositing;
use crate::cmd::serve::{serve, Args, Offer};
use anyhow::{bail, Context, Result};
use mpi::environment::Threading;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use render_backend::catalog::client_transfer_function;
use render_backend::tf::Lut;
use render_backend::{sortlast, RenderSettings};
use reprojection::{Camera, Catalog, DepthHeuristic, Frame25D, FrameSource, Lighting};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What rank 0 asks of the others, as JSON over MPI.
#[derive(serde::Serialize, serde::Deserialize)]
enum Command {
    /// Build transfer function `id` from a client's text (a preset or inline points).
    Tf {
        id: u64,
        spec: String,
    },
    Frame {
        tf: u64,
        camera: Camera,
        heuristic: DepthHeuristic,
        lighting: Lighting,
        compositing: Compositing,
    },
    Forget {
        id: u64,
    },
}

pub fn run(a: Args) -> Result<()> {
    let (universe, level) =
        mpi::initialize_with_threading(Threading::Serialized).context("MPI is initialized already")?;
    let world = universe.world();
    let rank = world.rank();
    let result = (|| {
        // Rank 0 calls MPI from the server's render threads, one at a time (a mutex).
        if level < Threading::Serialized {
            bail!("this MPI gives threading level {level:?}; serve --mpi needs Serialized");
        }
        start(&a, &world)
    })();
    // Only errors come back: a served job ends by a signal (see `root`).
    let e = result.err().map_or_else(|| "ended".to_string(), |e| format!("{e:#}"));
    eprintln!("error: rank {rank}: {e}");
    world.abort(2)
}

fn start(a: &Args, world: &SimpleCommunicator) -> Result<()> {
    let (rank, n) = (world.rank() as usize, world.size() as usize);
    let settings = a.ray.settings()?;
    sortlast::check_settings(&settings)?;
    if a.volume.len() != 1 || a.data_dir.is_some() {
        bail!("--mpi serves one --volume (its bricks are spread over the ranks), and no --data-dir");
    }
    let backend = super::BrickBackend::from_args(&a.backend)?;
    let (b, tf) = Bricked::open_scene(world, &a.volume[0], &a.tf, a.max_volume_mb, &settings)?;
    let b = b.with_backend(backend);
    println!(
        "voxwarp serve --mpi: rank {rank} of {n} (pid {}) holds voxels {:?} of {:?}, read in {:.0} ms",
        std::process::id(),
        b.brick().owned,
        b.tree.dims,
        b.read_ms
    );
    let luts = HashMap::from([(0, Ok(settings.lut(&tf)))]);
    let wait = Duration::from_secs_f64(a.rank_timeout);
    if rank != ROOT as usize {
        work(world, &b, &settings, luts, wait)
    } else {
        let luts = luts.into_iter().map(|(k, v)| (k, v.expect("built above"))).collect();
        let compositing = a.compositing;
        let look = settings.look();
        let root = Root { b, settings, luts, next: 1, wait, failed: None, compositing };
        let catalog = MpiCatalog {
            look,
            root: Arc::new(Mutex::new(root)),
            volume: a.volume[0].clone(),
            default_tf: a.tf.clone(),
            ranks: n,
        };
        let farewell = "the MPI job is ending: mpirun stopped this server (a rank died, or the job was cancelled)";
        let offer = Offer { backend: "mpi", ranks: Some(n as u32), farewell: Some(farewell.into()) };
        serve(a, Arc::new(catalog), offer)?;
        // Stopped by mpirun, which is ending the other ranks: MPI_Finalize would wait on them.
        std::process::exit(0)
    }
}

/// A rank other than 0: carries out commands until mpirun ends it.
fn work(
    world: &SimpleCommunicator,
    b: &Bricked,
    settings: &RenderSettings,
    mut luts: HashMap<u64, Result<Lut, String>>,
    wait: Duration,
) -> Result<()> {
    loop {
        let bytes = from_root::<u8>(world);
        match serde_json::from_slice::<Command>(&bytes).context("a command from rank 0")? {
            Command::Tf { id, spec } => {
                let lut = client_transfer_function(&spec).map(|tf| settings.lut(&tf));
                luts.insert(id, lut);
            }
            Command::Forget { id } => {
                luts.remove(&id);
            }
            Command::Frame { tf, camera, heuristic, lighting, compositing } => {
                let s = RenderSettings { heuristic, lighting, ..settings.clone() };
                match luts.get(&tf) {
                    Some(Ok(lut)) if compositing == Compositing::BinarySwap => {
                        // A partner that falls silent fails this frame here as on rank 0,
                        // which then refuses every later frame: the job is not trusted again.
                        if let Err(e) = swap_frame(world, b, &*b.caster(lut, &s), &camera, &s, wait, Phases::Overlapped)
                        {
                            tracing::error!("{e}");
                        }
                    }
                    Some(Ok(lut)) => {
                        // Never fails: it waits on rank 0 without a deadline.
                        let _ = worker_frame(world, &*b.caster(lut, &s), &camera, Phases::Overlapped);
                    }
                    Some(Err(e)) => worker_refuse(world, &format!("transfer function: {e}")),
                    None => worker_refuse(world, &format!("no transfer function {tf} here")),
                }
            }
        }
    }
}

/// Rank 0's state, behind one mutex: MPI is called by one thread at a time.
struct Root {
    b: Bricked,
    settings: RenderSettings,
    luts: HashMap<u64, Lut>,
    next: u64,
    wait: Duration,
    /// Set once a rank fell silent: the job renders nothing more.
    failed: Option<String>,
    compositing: Compositing,
}

impl Root {
    /// Sends a command to every other rank; one that takes none within the wait fails the job.
    fn tell(&mut self, cmd: &Command) -> Result<(), String> {
        let bytes = serde_json::to_vec(cmd).expect("commands serialize");
        let world = SimpleCommunicator::world();
        for r in 1..world.size() as usize {
            if let Err(e) = send(&world, r, bytes.clone(), self.wait) {
                tracing::error!("{e}");
                self.failed = Some(e.to_string());
                return Err(e.to_string());
            }
        }
        Ok(())
    }

    fn frame(
        &mut self,
        id: u64,
        camera: &Camera,
        heuristic: DepthHeuristic,
        lighting: Lighting,
    ) -> Result<Frame25D, String> {
        if let Some(f) = &self.failed {
            return Err(f.clone());
        }
        if !self.luts.contains_key(&id) {
            return Err(format!("transfer function {id} was forgotten"));
        }
        let compositing = self.compositing;
        self.tell(&Command::Frame { tf: id, camera: *camera, heuristic, lighting, compositing })?;
        let s = RenderSettings { heuristic, lighting, ..self.settings.clone() };
        let world = SimpleCommunicator::world();
        let caster = self.b.caster(&self.luts[&id], &s);
        let r = match compositing {
            Compositing::DirectSend => {
                root_frame(&world, &self.b, &*caster, camera, &s, self.wait, Phases::Overlapped).map(|c| c.out)
            }
            Compositing::BinarySwap => swap_frame(&world, &self.b, &*caster, camera, &s, self.wait, Phases::Overlapped)
                .map(|sw| sw.out.expect("rank 0 assembles the frame")),
        };
        match r {
            Ok(out) => Ok(out.frame),
            Err(e) => {
                if e.is_fatal() {
                    tracing::error!("{e}");
                    self.failed = Some(e.to_string());
                }
                Err(e.to_string())
            }
        }
    }
}

struct MpiCatalog {
    root: Arc<Mutex<Root>>,
    volume: String,
    default_tf: String,
    ranks: usize,
    look: reprojection::Look,
}

impl Catalog for MpiCatalog {
    fn look(&self) -> Option<reprojection::Look> {
        Some(self.look)
    }

    fn scenes(&self) -> Vec<String> {
        vec![self.volume.clone()]
    }

    fn default_scene(&self) -> (String, String) {
        (self.volume.clone(), self.default_tf.clone())
    }

    fn open(&self, scene: &str, tf: &str) -> Result<Arc<dyn FrameSource>, String> {
        if scene != self.volume {
            return Err(format!("this MPI job serves {} only", self.volume));
        }
        let mut root = self.root.lock().map_err(|_| "a render thread panicked".to_string())?;
        if let Some(f) = &root.failed {
            return Err(f.clone());
        }
        let id = if tf == self.default_tf {
            0
        } else {
            // Checked here first, so a bad one is refused before any rank builds it.
            let t = client_transfer_function(tf)?;
            let id = root.next;
            root.next += 1;
            let lut = root.settings.lut(&t);
            root.luts.insert(id, lut);
            root.tell(&Command::Tf { id, spec: tf.to_string() })?;
            id
        };
        let name = format!("{} / {tf} (mpi, {} ranks)", self.volume, self.ranks);
        Ok(Arc::new(MpiSource { root: self.root.clone(), id, name }))
    }
}

/// One client's scene: the job's volume with one transfer function.
struct MpiSource {
    root: Arc<Mutex<Root>>,
    id: u64,
    name: String,
}

impl FrameSource for MpiSource {
    fn render_frame(&self, camera: &Camera, heuristic: DepthHeuristic, lighting: Lighting) -> Result<Frame25D, String> {
        let mut root = self.root.lock().map_err(|_| "a render thread panicked".to_string())?;
        root.frame(self.id, camera, heuristic, lighting)
    }

    fn describe(&self) -> String {
        self.name.clone()
    }

    fn failed(&self) -> Option<String> {
        self.root.lock().ok()?.failed.clone()
    }
}

impl Drop for MpiSource {
    fn drop(&mut self) {
        // The default transfer function (0) stays: every new client starts with it.
        if self.id == 0 {
            return;
        }
        if let Ok(mut root) = self.root.lock() {
            root.luts.remove(&self.id);
            if root.failed.is_none() {
                let _ = root.tell(&Command::Forget { id: self.id });
            }
        }
    }
}
