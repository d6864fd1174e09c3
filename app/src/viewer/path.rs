//! Scripted head motion: `builtin:walk`, a slow walk around the volume with a turning head.

use reprojection::{Camera, Viewport};

#[derive(Clone, Copy, Debug)]
pub struct Walk {
    pub radius: f64,
}

impl Walk {
    /// The camera at `t` seconds: orbiting at ~12°/s with a ±8° head turn at 0.7 Hz and a bob.
    pub fn camera(&self, t: f64, viewport: Viewport) -> Camera {
        let yaw = 12.0 * t + 8.0 * (t * 0.7 * std::f64::consts::TAU).sin();
        let pitch = 15.0 + 4.0 * (t * 0.31 * std::f64::consts::TAU).sin();
        let distance = 0.85 + 0.05 * (t * 0.2 * std::f64::consts::TAU).sin();
        Camera::orbit(self.radius, yaw, pitch, 0.0, distance, 45.0, viewport)
    }
}
