//! Mouse and keys: left drag orbits, right drag pans, wheel zooms.

use glam::{DMat4, DVec3};
use reprojection::{Camera, Viewport};

pub struct Orbit {
    pub yaw: f64,
    pub pitch: f64,
    pub distance: f64,
    pub pan: (f64, f64),
}

impl Default for Orbit {
    fn default() -> Self {
        Self { yaw: 30.0, pitch: 15.0, distance: 1.0, pan: (0.0, 0.0) }
    }
}

impl Orbit {
    pub fn camera(&self, radius: f64, vp: Viewport) -> Camera {
        let mut c = Camera::orbit(radius, self.yaw, self.pitch, 0.0, self.distance, 45.0, vp);
        c.view = DMat4::from_translation(DVec3::new(self.pan.0, self.pan.1, 0.0)) * c.view;
        c
    }

    pub fn drag(&mut self, dx: f64, dy: f64) {
        self.yaw += dx * 0.3;
        self.pitch = (self.pitch + dy * 0.3).clamp(-89.0, 89.0);
    }

    pub fn pan_by(&mut self, dx: f64, dy: f64, radius: f64, height_px: f64) {
        let s = 2.0 * radius / height_px.max(1.0);
        self.pan.0 += dx * s;
        self.pan.1 -= dy * s;
    }

    /// Zooms; the camera may come inside the volume (the reprojectors clip at the near plane).
    pub fn zoom(&mut self, lines: f64) {
        self.distance = (self.distance * 0.9f64.powf(lines)).clamp(0.05, 10.0);
    }
}
