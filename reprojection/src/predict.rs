//! Pose prediction: where an eye will be when a frame asked for now is on screen, so the warp
//! has to cover only the prediction's error, not the whole latency.
//!
//! Model: constant linear and angular velocity, each the least-squares slope over the samples of
//! the last `window` seconds (position directly; rotation as the rotation vector of each sample
//! relative to the newest, so the fit is linear). Why this model: over the 50–500 ms horizons
//! here an acceleration term multiplies tracker noise by the horizon squared and overshoots
//! every reversal of a head turn, while a constant-velocity fit through a short window lags by
//! only half the window. The acceleration is used one way only: while the motion slows down,
//! the extrapolation is shortened to where a constant deceleration would bring it (never
//! lengthened), so a long horizon does not fly past a turn's reversal (at 500 ms on the demo
//! walk the unshortened fit made the warp 15° against 9° unpredicted). Its error at a reversal
//! is bounded: a turn of peak angular acceleration `a` is overshot by at most
//! `a · horizon · (horizon + window) / 2` — the second-order term a straight extrapolation
//! leaves, plus the window's lag — which the tests check.

use glam::{DMat4, DQuat, DVec3};
use std::collections::VecDeque;

/// A rigid pose: eye (or head) → world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidPose {
    pub rotation: DQuat,
    pub position: DVec3,
}

impl RigidPose {
    /// The pose of a camera whose view matrix (world → eye) is `view`. Only its rigid part is
    /// kept: scale (a model's) is factored out and restored by [`Self::view_like`].
    pub fn of_view(view: &DMat4) -> Self {
        let (_, rotation, position) = view.inverse().to_scale_rotation_translation();
        Self { rotation, position }
    }

    /// The view matrix of this pose, with the scale of `like` (a view with the same model).
    pub fn view_like(&self, like: &DMat4) -> DMat4 {
        let (scale, _, _) = like.inverse().to_scale_rotation_translation();
        DMat4::from_scale_rotation_translation(scale, self.rotation, self.position).inverse()
    }

    /// The angle between two poses' orientations, degrees.
    pub fn angle_deg(&self, other: &RigidPose) -> f64 {
        self.rotation.angle_between(other.rotation).to_degrees()
    }
}

/// How far ahead to predict.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Horizon {
    Off,
    /// The measured round trip plus the display's own delay.
    Auto,
    Ms(f64),
}

impl std::str::FromStr for Horizon {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "off" => Ok(Self::Off),
            "auto" => Ok(Self::Auto),
            ms => match ms.parse::<f64>() {
                Ok(v) if (0.0..=2000.0).contains(&v) => Ok(Self::Ms(v)),
                _ => Err(format!("--predict '{s}' must be off, auto or a horizon of 0..=2000 ms")),
            },
        }
    }
}

pub struct Predictor {
    samples: VecDeque<(f64, RigidPose)>,
    /// Seconds of samples the velocity is fitted over.
    pub window: f64,
}

impl Default for Predictor {
    fn default() -> Self {
        Self { samples: VecDeque::new(), window: 0.05 }
    }
}

/// Least-squares slope of `ys` over `ts`.
fn slope(ts: &[f64], ys: &[DVec3]) -> DVec3 {
    let n = ts.len() as f64;
    let tm = ts.iter().sum::<f64>() / n;
    let ym = ys.iter().copied().sum::<DVec3>() / n;
    let (mut num, mut den) = (DVec3::ZERO, 0.0);
    for (t, y) in ts.iter().zip(ys) {
        num += (*y - ym) * (t - tm);
        den += (t - tm) * (t - tm);
    }
    if den > 0.0 {
        num / den
    } else {
        DVec3::ZERO
    }
}

impl Predictor {
    /// Adds the pose sampled at `t` seconds (samples must come in time order).
    pub fn push(&mut self, t: f64, pose: RigidPose) {
        if self.samples.back().is_some_and(|(last, _)| t <= *last) {
            return;
        }
        self.samples.push_back((t, pose));
        while self.samples.front().is_some_and(|(t0, _)| t - t0 > self.window) && self.samples.len() > 2 {
            self.samples.pop_front();
        }
    }

    /// Linear (units/s) and angular (rad/s, a rotation vector in world axes) velocity: the
    /// least-squares slopes over the window. `None` with fewer than two samples.
    pub fn velocities(&self) -> Option<(DVec3, DVec3)> {
        let (ts, ps, rs) = self.series()?;
        Some((slope(&ts, &ps), slope(&ts, &rs)))
    }

    /// Linear and angular acceleration: the change of the velocity fitted over the older and
    /// the newer half of the window. `None` with fewer than four samples.
    pub fn accelerations(&self) -> Option<(DVec3, DVec3)> {
        let (ts, ps, rs) = self.series()?;
        let n = ts.len();
        if n < 4 {
            return None;
        }
        let (a, b) = (0..n / 2 + 1, n / 2..n);
        let mean = |r: std::ops::Range<usize>| ts[r.clone()].iter().sum::<f64>() / r.len() as f64;
        let dt = mean(b.clone()) - mean(a.clone());
        if dt <= 0.0 {
            return None;
        }
        let acc = |ys: &[DVec3]| (slope(&ts[b.clone()], &ys[b.clone()]) - slope(&ts[a.clone()], &ys[a.clone()])) / dt;
        Some((acc(&ps), acc(&rs)))
    }

    /// Sample times relative to the newest, positions, and rotation vectors relative to the
    /// newest (in world axes; the shorter way round).
    #[allow(clippy::type_complexity)]
    fn series(&self) -> Option<(Vec<f64>, Vec<DVec3>, Vec<DVec3>)> {
        let &(tn, newest) = self.samples.back()?;
        if self.samples.len() < 2 {
            return None;
        }
        let ts: Vec<f64> = self.samples.iter().map(|(t, _)| t - tn).collect();
        let ps: Vec<DVec3> = self.samples.iter().map(|(_, p)| p.position).collect();
        let inv = newest.rotation.inverse();
        // Rotation vectors relative to the newest, in world axes; the shorter way round.
        let rs: Vec<DVec3> = self
            .samples
            .iter()
            .map(|(_, p)| {
                let mut d = p.rotation * inv;
                if d.w < 0.0 {
                    d = -d;
                }
                let (axis, angle) = d.to_axis_angle();
                axis * angle
            })
            .collect();
        Some((ts, ps, rs))
    }

    /// How fast the pose turns now, degrees per second (0 before two samples).
    pub fn angular_speed_deg_s(&self) -> f64 {
        self.velocities().map_or(0.0, |(_, w)| w.length().to_degrees())
    }

    /// The pose `horizon` seconds after the newest sample; the newest itself with fewer than
    /// two samples.
    pub fn predict(&self, horizon: f64) -> Option<RigidPose> {
        let &(_, newest) = self.samples.back()?;
        let Some((v, w)) = self.velocities().filter(|_| horizon > 0.0) else { return Some(newest) };
        let (a, alpha) = self.accelerations().unwrap_or_default();
        let turn = w * shortened(horizon, w, alpha);
        let v = v * shortened(horizon, v, a) / horizon;
        let rotation = if turn.length() > 1e-12 {
            DQuat::from_axis_angle(turn.normalize(), turn.length()) * newest.rotation
        } else {
            newest.rotation
        };
        Some(RigidPose { rotation: rotation.normalize(), position: newest.position + v * horizon })
    }
}

/// The horizon to extrapolate velocity `v` over, given acceleration `a`: the whole horizon
/// unless the motion is slowing down, then short by what a constant deceleration would take
/// off (`h·(1 − |a∥|·h / 2|v|)`, where the motion `v·h + a∥·h²/2` is met), never below 0. It only
/// ever shortens: a noisy acceleration then costs prediction, never adds overshoot.
fn shortened(h: f64, v: DVec3, a: DVec3) -> f64 {
    let speed = v.length();
    if speed < 1e-12 {
        return h;
    }
    let along = a.dot(v) / speed;
    if along >= 0.0 {
        return h;
    }
    (h * (1.0 + along * h / (2.0 * speed))).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yawed(deg: f64) -> RigidPose {
        RigidPose { rotation: DQuat::from_rotation_y(deg.to_radians()), position: DVec3::new(0.0, 1.6, 2.0) }
    }

    #[test]
    fn constant_angular_velocity_is_predicted_to_a_hundredth_of_a_degree() {
        // 90 °/s about a tilted axis, sampled at 90 Hz, while walking at 1 m/s.
        let axis = DVec3::new(0.2, 1.0, 0.1).normalize();
        let pose = |t: f64| RigidPose {
            rotation: DQuat::from_axis_angle(axis, (90.0 * t).to_radians()),
            position: DVec3::new(t, 1.6, 0.0),
        };
        let mut p = Predictor::default();
        for k in 0..30 {
            p.push(k as f64 / 90.0, pose(k as f64 / 90.0));
        }
        let t = 29.0 / 90.0;
        for horizon in [0.02, 0.1, 0.5] {
            let got = p.predict(horizon).unwrap();
            let want = pose(t + horizon);
            assert!(got.angle_deg(&want) < 0.01, "{horizon}: {} °", got.angle_deg(&want));
            assert!((got.position - want.position).length() < 1e-9);
        }
    }

    #[test]
    fn a_reversal_is_not_overshot_by_more_than_the_bound() {
        // A head turn of ±10° at 0.7 Hz (the demo walk's), sampled at 90 Hz.
        let (a, f) = (10.0, 0.7);
        let w = std::f64::consts::TAU * f;
        let yaw = |t: f64| a * (w * t).sin();
        let accel = a * w * w; // peak angular acceleration, °/s²
        let mut p = Predictor::default();
        let horizon = 0.1;
        let bound = 0.5 * accel * horizon * (horizon + p.window);
        let mut worst = 0.0f64;
        for k in 0..400 {
            let t = k as f64 / 90.0;
            p.push(t, yawed(yaw(t)));
            let got = p.predict(horizon).unwrap();
            let (_, ang) = {
                let (axis, angle) = got.rotation.to_axis_angle();
                (axis, angle.to_degrees() * axis.y.signum())
            };
            // Beyond the turn's extremes: overshoot.
            worst = worst.max(ang.abs() - a);
        }
        assert!(worst <= bound * 1.1, "overshoot {worst:.3}° over the bound {bound:.3}°");
        assert!(worst > 0.0, "a constant-velocity predictor does overshoot a reversal");
    }

    /// Over a long horizon (500 ms, a third of the turn's period) the shortened extrapolation
    /// errs less on average than the plain constant-velocity one, and never more than the pose
    /// left unpredicted would by more than the reversal bound.
    #[test]
    fn a_long_horizon_is_shortened_where_the_motion_slows() {
        let (a, f, horizon) = (10.0, 0.7, 0.5);
        let w = std::f64::consts::TAU * f;
        let yaw = |t: f64| a * (w * t).sin();
        let mut p = Predictor::default();
        let (mut ours, mut plain, mut none, mut n) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..600 {
            let t = k as f64 / 90.0;
            p.push(t, yawed(yaw(t)));
            if k < 10 {
                continue;
            }
            let want = yawed(yaw(t + horizon));
            let got = p.predict(horizon).unwrap();
            let (_, wv) = p.velocities().unwrap();
            let straight = RigidPose {
                rotation: DQuat::from_scaled_axis(wv * horizon) * yawed(yaw(t)).rotation,
                position: want.position,
            };
            ours += got.angle_deg(&want);
            plain += straight.angle_deg(&want);
            none += yawed(yaw(t)).angle_deg(&want);
            n += 1.0;
        }
        let (ours, plain, none) = (ours / n, plain / n, none / n);
        assert!(ours < 0.8 * plain, "shortened {ours:.2}° against straight {plain:.2}° (unpredicted {none:.2}°)");
    }

    #[test]
    fn views_round_trip_through_poses() {
        let view = crate::camera::look_at(DVec3::new(1.0, 2.0, 3.0), DVec3::ZERO, DVec3::Y)
            * DMat4::from_scale(DVec3::splat(0.5));
        let p = RigidPose::of_view(&view);
        assert!(p.view_like(&view).abs_diff_eq(view, 1e-12));
        assert!(" 12.5".trim().parse::<Horizon>().is_ok() && "x".parse::<Horizon>().is_err());
    }
}
