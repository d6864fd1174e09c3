//! OpenXR actions for the hands, mapped onto the display core's [`Controller`]: grip grabs
//! (two hands scale), the trigger cycles the transfer function, the thumbstick steps the time
//! step (x) and the iso level (y).
//!
//! Bindings are suggested for the common controllers; the runtime picks the profile of what is
//! plugged in. The Khronos simple controller has no grip or stick: its select button grabs
//! and its menu button is the trigger.

use super::XrError;
use crate::viewer::core::grab::Controller;
use glam::{DMat4, DQuat, DVec3};
use openxr as xr;

/// One interaction profile's components for each action (`None`: the profile has none).
struct Profile {
    path: &'static str,
    grab: &'static str,
    trigger: &'static str,
    stick: Option<&'static str>,
}

const PROFILES: &[Profile] = &[
    Profile {
        path: "/interaction_profiles/khr/simple_controller",
        grab: "input/select/click",
        trigger: "input/menu/click",
        stick: None,
    },
    Profile {
        path: "/interaction_profiles/oculus/touch_controller",
        grab: "input/squeeze/value",
        trigger: "input/trigger/value",
        stick: Some("input/thumbstick"),
    },
    Profile {
        path: "/interaction_profiles/valve/index_controller",
        grab: "input/squeeze/value",
        trigger: "input/trigger/click",
        stick: Some("input/thumbstick"),
    },
    Profile {
        path: "/interaction_profiles/htc/vive_controller",
        grab: "input/squeeze/click",
        trigger: "input/trigger/click",
        stick: Some("input/trackpad"),
    },
    Profile {
        path: "/interaction_profiles/microsoft/motion_controller",
        grab: "input/squeeze/click",
        trigger: "input/trigger/value",
        stick: Some("input/thumbstick"),
    },
];

const HANDS: [&str; 2] = ["/user/hand/left", "/user/hand/right"];

/// A squeeze (or trigger) value counts as pressed from here; the runtime turns a click into 0/1.
const PRESSED: f32 = 0.5;

/// The action set, attached to the session, and each hand's grip space.
pub struct XrHands {
    set: xr::ActionSet,
    grab: xr::Action<f32>,
    trigger: xr::Action<f32>,
    stick: xr::Action<xr::Vector2f>,
    hands: [xr::Path; 2],
    spaces: [xr::Space; 2],
    /// The profiles the runtime took suggestions for.
    pub profiles: Vec<&'static str>,
}

impl XrHands {
    /// Creates the actions, suggests bindings per profile and attaches them. A runtime that
    /// takes no profile leaves the session without hands (`Err`, the caller goes on).
    pub fn new<G: xr::Graphics>(instance: &xr::Instance, session: &xr::Session<G>) -> Result<Self, XrError> {
        let set = instance.create_action_set("volume", "Volume", 0)?;
        let hands = [instance.string_to_path(HANDS[0])?, instance.string_to_path(HANDS[1])?];
        let grab = set.create_action::<f32>("grab", "Grab the volume", &hands)?;
        let trigger = set.create_action::<f32>("next_transfer_function", "Next transfer function", &hands)?;
        let stick = set.create_action::<xr::Vector2f>("stick", "Time step and iso level", &hands)?;
        let pose = set.create_action::<xr::Posef>("hand", "Hand pose", &hands)?;
        let mut profiles = Vec::new();
        for p in PROFILES {
            let mut bindings = Vec::new();
            for h in HANDS {
                let at = |c: &str| instance.string_to_path(&format!("{h}/{c}"));
                bindings.push(xr::Binding::new(&grab, at(p.grab)?));
                bindings.push(xr::Binding::new(&trigger, at(p.trigger)?));
                bindings.push(xr::Binding::new(&pose, at("input/grip/pose")?));
                if let Some(s) = p.stick {
                    bindings.push(xr::Binding::new(&stick, at(s)?));
                }
            }
            // A runtime refuses profiles it does not know (ERROR_PATH_UNSUPPORTED): skip those.
            match instance.suggest_interaction_profile_bindings(instance.string_to_path(p.path)?, &bindings) {
                Ok(()) => profiles.push(p.path),
                Err(e) => tracing::debug!("OpenXR: {} not taken: {e}", p.path),
            }
        }
        if profiles.is_empty() {
            return Err(XrError::Unavailable("the runtime took no controller profile".into()));
        }
        session.attach_action_sets(&[&set])?;
        let spaces = [
            pose.create_space(session, hands[0], xr::Posef::IDENTITY)?,
            pose.create_space(session, hands[1], xr::Posef::IDENTITY)?,
        ];
        Ok(Self { set, grab, trigger, stick, hands, spaces, profiles })
    }

    /// Syncs the actions and reads each hand at `time` (the frame's display time, so a grab
    /// moves the volume in the frame that shows the hand there). An inactive hand is `None`.
    pub fn read<G>(
        &self,
        session: &xr::Session<G>,
        base: &xr::Space,
        time: xr::Time,
    ) -> Result<[Option<Controller>; 2], XrError> {
        session.sync_actions(&[xr::ActiveActionSet::new(&self.set)])?;
        let mut out = [None; 2];
        for (k, &hand) in self.hands.iter().enumerate() {
            let grab = self.grab.state(session, hand)?;
            let trigger = self.trigger.state(session, hand)?;
            let stick = self.stick.state(session, hand)?;
            let loc = self.spaces[k].locate(base, time)?;
            let tracked = loc
                .location_flags
                .contains(xr::SpaceLocationFlags::ORIENTATION_VALID | xr::SpaceLocationFlags::POSITION_VALID);
            let world_from_hand = tracked.then(|| pose_matrix(&loc.pose)).flatten();
            if !(grab.is_active || trigger.is_active || stick.is_active || world_from_hand.is_some()) {
                continue;
            }
            let (sx, sy) = (stick.current_state.x, stick.current_state.y);
            out[k] = Some(Controller {
                world_from_hand,
                grip: grab.is_active && grab.current_state >= PRESSED,
                trigger: trigger.is_active && trigger.current_state >= PRESSED,
                stick: if stick.is_active && sx.is_finite() && sy.is_finite() {
                    [sx.clamp(-1.0, 1.0) as f64, sy.clamp(-1.0, 1.0) as f64]
                } else {
                    [0.0; 2]
                },
            });
        }
        Ok(out)
    }
}

impl XrHands {
    /// The interaction profile bound to the right hand now (the left's where the right has none).
    pub fn profile_in_use<G>(&self, instance: &xr::Instance, session: &xr::Session<G>) -> Option<String> {
        let profile = |h| session.current_interaction_profile(h).ok().filter(|p| *p != xr::Path::NULL);
        let p = profile(self.hands[1]).or_else(|| profile(self.hands[0]))?;
        instance.path_to_string(p).ok()
    }
}

/// A located pose as a matrix; `None` for a non-finite or non-unit orientation (a pose the
/// runtime flags valid but that would poison the grab).
fn pose_matrix(p: &xr::Posef) -> Option<DMat4> {
    let (o, t) = (p.orientation, p.position);
    let q = DQuat::from_xyzw(o.x as f64, o.y as f64, o.z as f64, o.w as f64);
    let t = DVec3::new(t.x as f64, t.y as f64, t.z as f64);
    (q.is_finite() && t.is_finite() && (q.length() - 1.0).abs() < 1e-3)
        .then(|| DMat4::from_rotation_translation(q.normalize(), t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_that_is_not_a_rotation_is_refused() {
        let pose = |w: f32, x: f32| xr::Posef {
            orientation: xr::Quaternionf { x: 0.0, y: 0.0, z: 0.0, w },
            position: xr::Vector3f { x, y: 0.0, z: 0.0 },
        };
        assert!(pose_matrix(&pose(1.0, 0.2)).is_some());
        assert!(pose_matrix(&pose(0.0, 0.2)).is_none(), "zero quaternion");
        assert!(pose_matrix(&pose(1.0, f32::NAN)).is_none());
    }
}
