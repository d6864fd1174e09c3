//! The render server's scenes: the volumes it was started with, and files inside its data
//! folder (see [`crate::paths`]). Loaded volumes are shared between clients, and kept in a cache
//! keyed by what was loaded (the canonical path, so `v.raw` and `./v.raw` are one entry) and
//! bounded in bytes: the least recently used go first.

use crate::backend::{BackendKind, Renderer};
use crate::io::LoadOptions;
use crate::paths::resolve_in;
use crate::raycast::RenderSettings;
use crate::tf::TransferFunction;
use crate::volume::Volume;
use reprojection::{Catalog, FrameSource};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

/// The longest inline transfer function a client may send, in bytes.
pub const MAX_INLINE_TF: usize = 16 << 10;

pub struct VolumeCatalog {
    /// Volume specs given at start (`--volume`), offered by that name.
    pub volumes: Vec<String>,
    pub data_dir: Option<PathBuf>,
    pub default_tf: String,
    pub settings: RenderSettings,
    pub backend: BackendKind,
    pub load: LoadOptions,
    /// The most voxel bytes the cache keeps (a volume in use stays alive while it is used).
    pub cache_bytes: u64,
    cache: Mutex<Vec<(String, Arc<Volume>)>>,
    /// `default_tf`, resolved once: it may be the server's own file.
    default: OnceLock<Result<TransferFunction, String>>,
}

/// What [`VolumeCatalog`] holds now.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CacheStats {
    pub entries: usize,
    pub bytes: u64,
}

impl VolumeCatalog {
    pub fn new(
        volumes: Vec<String>,
        data_dir: Option<PathBuf>,
        default_tf: String,
        settings: RenderSettings,
        backend: BackendKind,
    ) -> Self {
        Self {
            volumes,
            data_dir,
            default_tf,
            settings,
            backend,
            load: LoadOptions::default(),
            cache_bytes: 4 << 30,
            cache: Mutex::new(Vec::new()),
            default: OnceLock::new(),
        }
    }

    /// What a client's transfer-function spec names: the server's default (its own file, read
    /// once), inline control points (`{"points": …}`, capped), or a preset. A client never
    /// makes the server open a file.
    pub fn transfer_function(&self, spec: &str) -> Result<TransferFunction, String> {
        if spec == self.default_tf {
            return self.default.get_or_init(|| TransferFunction::from_spec(spec).map_err(|e| e.to_string())).clone();
        }
        client_transfer_function(spec)
    }

    pub fn cache_stats(&self) -> CacheStats {
        let c = self.cache.lock().map(|c| c.iter().map(|(_, v)| v.voxel_bytes() as u64).collect::<Vec<_>>());
        let sizes = c.unwrap_or_default();
        CacheStats { entries: sizes.len(), bytes: sizes.iter().sum() }
    }

    /// The time series `scene` names (an offered spec, or a data-folder file), if it is one.
    fn series(&self, scene: &str) -> Result<Option<crate::io::TimeSeries>, String> {
        let (path, opts) = if self.volumes.iter().any(|v| v == scene) {
            (PathBuf::from(scene), self.load.clone())
        } else if let Some(dir) = &self.data_dir {
            if scene.contains('%') {
                return Err(format!(
                    "'{scene}': numbered series are offered with --volume, not opened from the data folder"
                ));
            }
            match resolve_in(dir, scene) {
                Ok(p) => (p, LoadOptions { confine: Some(dir.clone()), ..self.load.clone() }),
                Err(_) => return Ok(None),
            }
        } else {
            return Ok(None);
        };
        if scene.starts_with("builtin:") || scene == "brainsmall" {
            return Ok(None);
        }
        crate::io::TimeSeries::open(&path, &opts).map_err(|e| e.to_string())
    }

    fn volume(&self, scene: &str) -> Result<Arc<Volume>, String> {
        // The key: an offered spec as given, a data-folder file by its canonical path.
        let (key, opts) = if self.volumes.iter().any(|v| v == scene) {
            (scene.to_string(), self.load.clone())
        } else if let Some(dir) = &self.data_dir {
            let path = resolve_in(dir, scene).map_err(|e| e.to_string())?;
            (path.to_string_lossy().into_owned(), LoadOptions { confine: Some(dir.clone()), ..self.load.clone() })
        } else {
            return Err(format!("'{scene}' is not a scene this server offers"));
        };
        {
            let mut c = self.cache.lock().map_err(|_| "catalog poisoned")?;
            if let Some(k) = c.iter().position(|(k, _)| *k == key) {
                let hit = c.remove(k);
                let v = hit.1.clone();
                c.push(hit);
                return Ok(v);
            }
        }
        let vol = Arc::new(crate::io::load(&key, &opts).map_err(|e| e.to_string())?);
        let mut c = self.cache.lock().map_err(|_| "catalog poisoned")?;
        c.push((key, vol.clone()));
        let mut total: u64 = c.iter().map(|(_, v)| v.voxel_bytes() as u64).sum();
        // Oldest first; the newest stays even when it alone is over the budget.
        while total > self.cache_bytes && c.len() > 1 {
            let (k, v) = c.remove(0);
            total -= v.voxel_bytes() as u64;
            tracing::info!("scene cache: dropped {k} ({} MiB)", v.voxel_bytes() >> 20);
        }
        Ok(vol)
    }
}

impl Catalog for VolumeCatalog {
    fn scenes(&self) -> Vec<String> {
        self.volumes.clone()
    }

    fn look(&self) -> Option<reprojection::Look> {
        Some(self.settings.look())
    }

    fn default_scene(&self) -> (String, String) {
        (self.volumes.first().cloned().unwrap_or_else(|| "builtin:marschner-lobb".into()), self.default_tf.clone())
    }

    fn open(&self, scene: &str, tf: &str) -> Result<Arc<dyn FrameSource>, String> {
        if let Some(series) = self.series(scene)? {
            let tf = self.transfer_function(tf)?;
            let r = crate::series::SeriesRenderer::new(series, &tf, self.settings.clone(), self.backend.clone())?;
            return Ok(Arc::new(r));
        }
        let vol = self.volume(scene)?;
        // `window` is the volume's own (DICOM Window Center/Width).
        let tf = if tf == "window" {
            TransferFunction::for_volume(tf, &vol).map_err(|e| e.to_string())?
        } else {
            self.transfer_function(tf)?
        };
        let r = Renderer::new(vol, &tf, self.settings.clone(), self.backend.clone()).map_err(|e| e.to_string())?;
        Ok(Arc::new(r))
    }
}

/// A transfer function a client asked for: a preset, or inline control points up to
/// [`MAX_INLINE_TF`] bytes; never a file on the server.
pub fn client_transfer_function(spec: &str) -> Result<TransferFunction, String> {
    if spec.trim_start().starts_with('{') {
        if spec.len() > MAX_INLINE_TF {
            return Err(format!(
                "an inline transfer function of {} bytes is over the {MAX_INLINE_TF} allowed",
                spec.len()
            ));
        }
        return TransferFunction::from_json("inline", spec).map_err(|e| e.to_string());
    }
    if spec.ends_with(".json") {
        return Err(format!(
            "transfer function '{spec}': clients may name presets or send inline control points, not files"
        ));
    }
    TransferFunction::from_spec(spec).map_err(|e| e.to_string())
}
