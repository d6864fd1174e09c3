//! The render server's scenes: the volumes it was started with, and files inside its data
//! folder (see [`crate::paths`]). Loaded volumes are kept and shared between clients.

use crate::backend::{BackendKind, Renderer};
use crate::io::LoadOptions;
use crate::paths::resolve_in;
use crate::raycast::RenderSettings;
use crate::tf::TransferFunction;
use crate::volume::Volume;
use reprojection::{Catalog, FrameSource};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

pub struct VolumeCatalog {
    /// Volume specs given at start (`--volume`), offered by that name.
    pub volumes: Vec<String>,
    pub data_dir: Option<PathBuf>,
    pub default_tf: String,
    pub settings: RenderSettings,
    pub backend: BackendKind,
    pub load: LoadOptions,
    cache: Mutex<HashMap<String, Arc<Volume>>>,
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
            cache: Mutex::new(HashMap::new()),
        }
    }

    fn volume(&self, scene: &str) -> Result<Arc<Volume>, String> {
        if let Some(v) = self.cache.lock().map_err(|_| "catalog poisoned")?.get(scene) {
            return Ok(v.clone());
        }
        let spec = if self.volumes.iter().any(|v| v == scene) {
            scene.to_string()
        } else if let Some(dir) = &self.data_dir {
            resolve_in(dir, scene).map_err(|e| e.to_string())?.to_string_lossy().into_owned()
        } else {
            return Err(format!("'{scene}' is not a scene this server offers"));
        };
        let vol = Arc::new(crate::io::load(&spec, &self.load).map_err(|e| e.to_string())?);
        self.cache.lock().map_err(|_| "catalog poisoned")?.insert(scene.to_string(), vol.clone());
        Ok(vol)
    }
}

impl Catalog for VolumeCatalog {
    fn scenes(&self) -> Vec<String> {
        self.volumes.clone()
    }

    fn default_scene(&self) -> (String, String) {
        (self.volumes.first().cloned().unwrap_or_else(|| "builtin:marschner-lobb".into()), self.default_tf.clone())
    }

    fn open(&self, scene: &str, tf: &str) -> Result<Arc<dyn FrameSource>, String> {
        if tf.ends_with(".json") {
            return Err(format!("transfer function '{tf}': clients may name presets only, not files"));
        }
        let tf = TransferFunction::from_spec(tf).map_err(|e| e.to_string())?;
        let vol = self.volume(scene)?;
        let r = Renderer::new(vol, &tf, self.settings.clone(), self.backend.clone()).map_err(|e| e.to_string())?;
        Ok(Arc::new(r))
    }
}
