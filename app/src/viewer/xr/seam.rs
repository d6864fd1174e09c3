//! The XR frame loop's logic without a runtime: OpenXR poses and fovs to voxwarp cameras, the
//! predicted display time to request timestamps, and the session lifecycle. The runtime-facing
//! loop (`session.rs`) only converts types and calls these, so all of it is tested here.
//!
//! OpenXR conventions: right-handed, +y up, −z forward (as ours); an `XrPosef` is the pose of the
//! view in the reference space (view → space), so the view matrix is its inverse; an `XrFovf`
//! gives four angles, left and down usually negative.

use glam::{DMat4, DQuat, DVec3};
use reprojection::camera::off_axis_from_fov;
use reprojection::{Camera, Fov, Viewport};

/// One located view, in plain types (from `XrView`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct XrView {
    pub orientation: DQuat,
    pub position: DVec3,
    pub fov: Fov,
}

/// `XrPosef` (view → reference space) → view matrix (reference space → eye).
pub fn view_matrix(orientation: DQuat, position: DVec3) -> DMat4 {
    DMat4::from_rotation_translation(orientation.normalize(), position).inverse()
}

/// `XrFovf` → off-axis projection, NDC z ∈ [0, 1] (wgpu and Vulkan).
pub fn projection(fov: Fov, near: f64, far: f64) -> DMat4 {
    off_axis_from_fov(fov, near, far)
}

/// Where the volume sits in the reference space: centred `distance` m in front of the space's
/// origin at eye height, scaled so its longest side is `size` m.
pub fn volume_model(distance: f64, size: f64) -> DMat4 {
    DMat4::from_translation(DVec3::new(0.0, 0.0, -distance)) * DMat4::from_scale(DVec3::splat(size))
}

/// The two eyes' cameras: model-view = view · model, projection from the eye's fov.
pub fn eye_cameras(views: &[XrView; 2], model: DMat4, viewport: Viewport, near: f64, far: f64) -> [Camera; 2] {
    views.map(|v| Camera {
        view: view_matrix(v.orientation, v.position) * model,
        proj: projection(v.fov, near, far),
        viewport,
    })
}

/// The stereo request's timestamp: the predicted display time (an `XrTime`, ns), so a frame's
/// age is measured against the moment it will be seen. Times before the epoch clamp to 0.
pub fn request_timestamp(predicted_display_time_ns: i64) -> u64 {
    predicted_display_time_ns.max(0) as u64
}

/// `XrSessionState`, as far as the loop cares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum XrState {
    Idle,
    Ready,
    Synchronized,
    Visible,
    Focused,
    Stopping,
    LossPending,
    Exiting,
}

/// What the loop must do after a state change.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    Nothing,
    /// `xrBeginSession`.
    Begin,
    /// `xrEndSession`.
    End,
    /// Leave the loop and destroy the session.
    Exit,
}

/// The session lifecycle: which calls each state asks for, and whether frames run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Lifecycle {
    pub state: XrState,
    pub running: bool,
    /// The app asked to leave (`xrRequestExitSession`); the runtime answers with stopping.
    pub exit_requested: bool,
}

impl Default for Lifecycle {
    fn default() -> Self {
        Self { state: XrState::Idle, running: false, exit_requested: false }
    }
}

impl Lifecycle {
    pub fn on_state(&mut self, s: XrState) -> Step {
        self.state = s;
        match s {
            XrState::Ready if !self.running => {
                self.running = true;
                Step::Begin
            }
            XrState::Stopping if self.running => {
                self.running = false;
                Step::End
            }
            XrState::LossPending | XrState::Exiting => {
                self.running = false;
                Step::Exit
            }
            _ => Step::Nothing,
        }
    }

    /// Whether to run `xrWaitFrame`/`xrBeginFrame`/`xrEndFrame`.
    pub fn frames_run(&self) -> bool {
        self.running
    }

    /// Whether the images are seen: only then is rendering worth it (`shouldRender` aside).
    pub fn visible(&self) -> bool {
        matches!(self.state, XrState::Visible | XrState::Focused)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn fov(l: f64, r: f64, u: f64, d: f64) -> Fov {
        Fov { left: l.to_radians(), right: r.to_radians(), up: u.to_radians(), down: d.to_radians() }
    }

    #[test]
    fn identity_pose_looks_down_minus_z() {
        let v = view_matrix(DQuat::IDENTITY, DVec3::ZERO);
        assert!(v.abs_diff_eq(DMat4::IDENTITY, 1e-12));
        // A point 2 m ahead of a head at (1, 1.6, 3) is 2 m down −z in eye space.
        let v = view_matrix(DQuat::IDENTITY, DVec3::new(1.0, 1.6, 3.0));
        let p = v.transform_point3(DVec3::new(1.0, 1.6, 1.0));
        assert!(p.abs_diff_eq(DVec3::new(0.0, 0.0, -2.0), 1e-12));
    }

    #[test]
    fn turning_the_head_left_moves_the_world_right() {
        // +90° about +y turns −z (forward) to −x: the head looks left.
        let q = DQuat::from_rotation_y(90f64.to_radians());
        let v = view_matrix(q, DVec3::ZERO);
        let ahead = v.transform_point3(DVec3::new(-1.0, 0.0, 0.0));
        assert!(ahead.abs_diff_eq(DVec3::new(0.0, 0.0, -1.0), 1e-12), "{ahead}");
    }

    #[test]
    fn asymmetric_fov_edges_land_on_the_ndc_edges() {
        // A typical HMD eye: wider to the outside than to the nose.
        let f = fov(-52.0, 38.0, 45.0, -53.0);
        let p = projection(f, 0.05, 100.0);
        let z = -3.0;
        for (x, y, want) in [
            (f.left.tan() * -z, 0.0, (-1.0, None)),
            (f.right.tan() * -z, 0.0, (1.0, None)),
            (0.0, f.up.tan() * -z, (1.0, Some(()))),
            (0.0, f.down.tan() * -z, (-1.0, Some(()))),
        ] {
            let c = p * glam::DVec4::new(x, y, z, 1.0);
            let n = c.truncate() / c.w;
            let got = if want.1.is_some() { n.y } else { n.x };
            assert!((got - want.0).abs() < 1e-12, "({x}, {y}) → {n}");
            assert!((0.0..=1.0).contains(&n.z));
        }
        // Near maps to 0 and far to 1 (wgpu's depth range).
        let near = p * glam::DVec4::new(0.0, 0.0, -0.05, 1.0);
        let far = p * glam::DVec4::new(0.0, 0.0, -100.0, 1.0);
        assert!((near.z / near.w).abs() < 1e-12 && (far.z / far.w - 1.0).abs() < 1e-9);
    }

    #[test]
    fn eye_cameras_see_the_volume_centre_ahead_of_each_eye() {
        let model = volume_model(0.8, 0.5);
        let f = fov(-45.0, 45.0, 45.0, -45.0);
        let ipd = 0.064;
        let views = [-1.0, 1.0].map(|s| XrView {
            orientation: DQuat::IDENTITY,
            position: DVec3::new(s * ipd / 2.0, 0.0, 0.0),
            fov: f,
        });
        let cams = eye_cameras(&views, model, Viewport::new(100, 100), 0.05, 10.0);
        let centre = |c: &Camera| c.project(DVec3::ZERO).unwrap();
        let (l, r) = (centre(&cams[0]), centre(&cams[1]));
        // The centre appears right of centre for the left eye and left of it for the right.
        assert!(l.x > 50.0 && r.x < 50.0, "{l} {r}");
        assert!((l.y - 50.0).abs() < 1e-9 && (r.y - 50.0).abs() < 1e-9);
        assert!((l.x - 50.0 + (r.x - 50.0)).abs() < 1e-9, "symmetric disparity");
    }

    #[test]
    fn timestamps_follow_the_predicted_display_time() {
        assert_eq!(request_timestamp(1_234_567_890), 1_234_567_890);
        assert_eq!(request_timestamp(-5), 0);
        let a = request_timestamp(10_000_000);
        let b = request_timestamp(10_000_000 + 11_111_111);
        assert!(b > a);
    }

    #[test]
    fn lifecycle_begins_on_ready_ends_on_stopping_and_exits() {
        let mut l = Lifecycle::default();
        assert!(!l.frames_run());
        assert_eq!(l.on_state(XrState::Idle), Step::Nothing);
        assert_eq!(l.on_state(XrState::Ready), Step::Begin);
        assert!(l.frames_run() && !l.visible());
        assert_eq!(l.on_state(XrState::Synchronized), Step::Nothing);
        assert_eq!(l.on_state(XrState::Visible), Step::Nothing);
        assert!(l.visible());
        assert_eq!(l.on_state(XrState::Focused), Step::Nothing);
        assert_eq!(l.on_state(XrState::Visible), Step::Nothing);
        assert_eq!(l.on_state(XrState::Synchronized), Step::Nothing);
        assert_eq!(l.on_state(XrState::Stopping), Step::End);
        assert!(!l.frames_run());
        assert_eq!(l.on_state(XrState::Idle), Step::Nothing);
        // A runtime may make the session ready again (the user put the headset back on).
        assert_eq!(l.on_state(XrState::Ready), Step::Begin);
        assert_eq!(l.on_state(XrState::LossPending), Step::Exit);
        assert!(!l.frames_run());
        let mut l = Lifecycle::default();
        assert_eq!(l.on_state(XrState::Exiting), Step::Exit);
    }

    #[test]
    fn a_repeated_ready_does_not_begin_twice() {
        let mut l = Lifecycle::default();
        assert_eq!(l.on_state(XrState::Ready), Step::Begin);
        assert_eq!(l.on_state(XrState::Ready), Step::Nothing);
        assert_eq!(l.on_state(XrState::Stopping), Step::End);
        assert_eq!(l.on_state(XrState::Stopping), Step::Nothing);
    }

    proptest! {
        /// The view matrix inverts the pose for any rotation and position.
        #[test]
        fn view_inverts_pose(ax in -1.0f64..1.0, ay in -1.0f64..1.0, az in -1.0f64..1.0, ang in -3.1f64..3.1,
                             px in -5.0f64..5.0, py in -5.0f64..5.0, pz in -5.0f64..5.0) {
            let axis = DVec3::new(ax, ay, az);
            prop_assume!(axis.length() > 1e-3);
            let q = DQuat::from_axis_angle(axis.normalize(), ang);
            let pos = DVec3::new(px, py, pz);
            let v = view_matrix(q, pos);
            // The eye itself maps to the origin, and the eye's forward to −z.
            prop_assert!(v.transform_point3(pos).length() < 1e-9);
            let fwd = v.transform_vector3(q * DVec3::NEG_Z);
            prop_assert!(fwd.abs_diff_eq(DVec3::NEG_Z, 1e-9));
        }
    }
}
