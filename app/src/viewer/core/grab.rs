//! Hands on the volume. A grab carries the volume with the hand, moved and turned; two hands
//! scale it about their midpoint by the change of their distance. The volume's pose
//! (`world_from_object`) is part of every model-view, of the requests and of the warp alike, so
//! the server renders what the eye sees and reprojection hides a grab's latency as it hides a
//! head turn.

use super::super::tracker::Flystick;
use glam::{DMat4, DVec3};
use serde::Serialize;

/// One tracked hand: where it is and whether it grips.
#[derive(Clone, Copy, Debug)]
pub struct Hand {
    pub world_from_hand: DMat4,
    pub grip: bool,
}

#[derive(Clone, Copy, Debug)]
enum Held {
    Free,
    /// The object in the hand's frame, fixed while held.
    One {
        hand: usize,
        hand_from_object: DMat4,
    },
    Two {
        distance: f64,
        mid: DVec3,
        world_from_object: DMat4,
    },
}

#[derive(Clone, Debug)]
pub struct Grab {
    pub world_from_object: DMat4,
    held: Held,
    pub grabs: u32,
}

impl Default for Grab {
    fn default() -> Self {
        Self { world_from_object: DMat4::IDENTITY, held: Held::Free, grabs: 0 }
    }
}

/// Two hands closer than this do not scale (a scale from a near-zero distance would explode).
const MIN_SPAN: f64 = 0.02;

impl Grab {
    /// Follows the hands (`None`: untracked, which lets go).
    pub fn update(&mut self, hands: &[Option<Hand>]) {
        let gripping: Vec<(usize, Hand)> =
            hands.iter().enumerate().filter_map(|(i, h)| h.filter(|h| h.grip).map(|h| (i, h))).collect();
        let pos = |h: &Hand| h.world_from_hand.w_axis.truncate();
        self.held = match (self.held, &gripping[..]) {
            (_, []) => Held::Free,
            (Held::One { hand, hand_from_object }, [(i, h)]) if *i == hand => {
                self.world_from_object = h.world_from_hand * hand_from_object;
                self.held
            }
            (_, [(i, h)]) => {
                self.grabs += 1;
                Held::One { hand: *i, hand_from_object: h.world_from_hand.inverse() * self.world_from_object }
            }
            (held, [(_, a), (_, b), ..]) => {
                let (d, mid) = (pos(a).distance(pos(b)), (pos(a) + pos(b)) * 0.5);
                match held {
                    Held::Two { distance, mid: mid0, world_from_object } if distance > MIN_SPAN => {
                        let s = d / distance;
                        self.world_from_object = DMat4::from_translation(mid)
                            * DMat4::from_scale(DVec3::splat(s))
                            * DMat4::from_translation(-mid0)
                            * world_from_object;
                        held
                    }
                    _ => Held::Two { distance: d, mid, world_from_object: self.world_from_object },
                }
            }
        };
    }

    /// How far the volume is turned from where it started, degrees.
    pub fn turn_deg(&self) -> f64 {
        let (_, r, _) = self.world_from_object.to_scale_rotation_translation();
        r.to_axis_angle().1.to_degrees()
    }
}

/// What a controller does besides grabbing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action {
    /// The trigger (a Flystick's button 1): the next transfer function.
    NextTransferFunction,
    /// The stick pushed left or right: one time step back or on.
    Step(i32),
    /// The stick pushed up or down: the iso level up or down.
    Iso(i32),
}

/// One hand-held controller at one vsync, whatever drives it: a wall's Flystick or an OpenXR
/// controller's actions. Both map onto the same grab and actions.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Controller {
    /// `None`: not tracked now (its buttons still count).
    pub world_from_hand: Option<DMat4>,
    pub grip: bool,
    pub trigger: bool,
    /// Thumbstick or joystick, each axis in [−1, 1].
    pub stick: [f64; 2],
}

impl From<Flystick> for Controller {
    /// DTrack's Flystick: button 0 (the trigger under the index finger) grips, button 1 is
    /// the "trigger" action, the joystick is the stick.
    fn from(f: Flystick) -> Self {
        Self {
            world_from_hand: f.pose.map(|p| DMat4::from_translation(p.position) * DMat4::from_mat3(p.rotation)),
            grip: f.pressed(0),
            trigger: f.pressed(1),
            stick: f.joystick,
        }
    }
}

/// Turns one controller's states into a hand and actions, on presses (edges), not while held.
#[derive(Clone, Debug, Default)]
pub struct ControllerInput {
    last: Option<Controller>,
}

/// A stick counts as pushed past this deflection.
const PUSH: f64 = 0.7;

impl ControllerInput {
    pub fn update(&mut self, c: Option<Controller>) -> (Option<Hand>, Vec<Action>) {
        let Some(c) = c else {
            self.last = None;
            return (None, vec![]);
        };
        let was = self.last.unwrap_or(Controller { trigger: false, stick: [0.0; 2], ..c });
        let mut actions = vec![];
        if c.trigger && !was.trigger {
            actions.push(Action::NextTransferFunction);
        }
        let pushed = |v: f64| {
            if v > PUSH {
                1
            } else if v < -PUSH {
                -1
            } else {
                0
            }
        };
        let (x, y) = (pushed(c.stick[0]), pushed(c.stick[1]));
        if x != 0 && x != pushed(was.stick[0]) {
            actions.push(Action::Step(x));
        }
        if y != 0 && y != pushed(was.stick[1]) {
            actions.push(Action::Iso(y));
        }
        self.last = Some(c);
        (c.world_from_hand.map(|m| Hand { world_from_hand: m, grip: c.grip }), actions)
    }
}

/// The hands on the display (a wall's Flysticks, a headset's controllers): their grab, and
/// their actions applied as they fire.
#[derive(Clone, Debug, Default)]
pub struct Hands {
    inputs: Vec<ControllerInput>,
    pub grab: Grab,
    pub actions: Vec<Action>,
    /// The transfer functions the trigger cycles through (the first is the one shown at start).
    pub tfs: Vec<String>,
    tf_index: usize,
    /// Whether a controller was ever seen.
    pub seen: bool,
}

/// The iso level's step per joystick push.
const ISO_STEP: f32 = 0.05;

impl Hands {
    /// Cycles from `tf` through the presets.
    pub fn new(tf: &str) -> Self {
        let mut tfs = vec![tf.to_string()];
        tfs.extend(["iso:0.3", "translucent", "ramp"].iter().filter(|p| **p != tf).map(|p| p.to_string()));
        Self { tfs, ..Default::default() }
    }

    /// The transfer function shown now.
    pub fn tf(&self) -> &str {
        self.tfs.get(self.tf_index).map_or("", |s| s.as_str())
    }

    /// Takes one vsync's controller states, one per hand; returns the transfer function to
    /// send, where an action changed it, and the time steps to move by.
    /// `object_from_tracker`: the display's model inverted (the wall's, the headset's volume
    /// placement), so the grab is made in the volume's object space, where the model-views
    /// apply it.
    pub fn update(&mut self, controllers: &[Option<Controller>], object_from_tracker: DMat4) -> (Option<String>, i32) {
        self.seen |= controllers.iter().any(Option::is_some);
        self.inputs.resize_with(controllers.len().max(self.inputs.len()), Default::default);
        let mut hands = Vec::with_capacity(controllers.len());
        let mut actions = vec![];
        for (input, c) in self.inputs.iter_mut().zip(controllers) {
            let (hand, a) = input.update(*c);
            hands.push(hand.map(|h| Hand { world_from_hand: object_from_tracker * h.world_from_hand, ..h }));
            actions.extend(a);
        }
        self.grab.update(&hands);
        let (mut tf, mut steps) = (None, 0);
        for a in &actions {
            match a {
                Action::NextTransferFunction if !self.tfs.is_empty() => {
                    self.tf_index = (self.tf_index + 1) % self.tfs.len();
                    tf = Some(self.tf().to_string());
                }
                Action::Step(k) => steps += k,
                Action::Iso(k) => {
                    let cur = self.tf().to_string();
                    let level = match cur.split_once(':') {
                        Some(("iso", l)) => l.parse::<f32>().ok(),
                        _ if cur == "iso" => Some(0.5),
                        _ => None,
                    };
                    if let Some(l) = level {
                        let next = format!("iso:{:.2}", (l + *k as f32 * ISO_STEP).clamp(0.05, 0.95));
                        self.tfs[self.tf_index] = next.clone();
                        tf = Some(next);
                    }
                }
                Action::NextTransferFunction => {}
            }
        }
        self.actions.extend(actions);
        (tf, steps)
    }
}

/// What the hands did, for the report.
#[derive(Clone, Debug, Default, Serialize)]
pub struct InteractionReport {
    pub grabs: u32,
    /// The volume's turn at the end, degrees.
    pub turn_deg: f64,
    /// Its move at the end, metres.
    pub moved_m: f64,
    pub scale: f64,
    pub tf_changes: u32,
    pub steps: i32,
    pub iso_changes: u32,
}

impl InteractionReport {
    pub fn of(g: &Grab, actions: &[Action]) -> Self {
        let (s, _, t) = g.world_from_object.to_scale_rotation_translation();
        Self {
            grabs: g.grabs,
            turn_deg: g.turn_deg(),
            moved_m: t.length(),
            scale: s.x,
            tf_changes: actions.iter().filter(|a| **a == Action::NextTransferFunction).count() as u32,
            steps: actions.iter().map(|a| if let Action::Step(k) = a { *k } else { 0 }).sum(),
            iso_changes: actions.iter().filter(|a| matches!(a, Action::Iso(_))).count() as u32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    fn hand(p: DVec3, yaw_deg: f64, grip: bool) -> Option<Hand> {
        let r = DQuat::from_rotation_y(yaw_deg.to_radians());
        Some(Hand { world_from_hand: DMat4::from_rotation_translation(r, p), grip })
    }

    /// A grab keeps the grabbed point under the hand: turning the hand 30° about itself turns
    /// the volume 30° about the hand, and a point of the volume follows; letting go keeps it
    /// there, and moving the free hand does nothing. Checked against the rigid motion in f64.
    #[test]
    fn one_hand_carries_the_volume_rigidly() {
        let mut g = Grab::default();
        let at = DVec3::new(0.3, 0.0, 0.5);
        g.update(&[hand(at, 0.0, false)]);
        assert_eq!(g.world_from_object, DMat4::IDENTITY, "no grip, no move");
        g.update(&[hand(at, 0.0, true)]);
        g.update(&[hand(at + DVec3::X * 0.1, 30.0, true)]);
        assert_eq!(g.grabs, 1);
        assert!((g.turn_deg() - 30.0).abs() < 1e-9, "{}", g.turn_deg());
        // The volume's centre (the origin) went round the hand.
        let rel = DQuat::from_rotation_y(30f64.to_radians()) * (DVec3::ZERO - at);
        let want = at + DVec3::X * 0.1 + rel;
        assert!((g.world_from_object.transform_point3(DVec3::ZERO) - want).length() < 1e-12);
        let kept = g.world_from_object;
        g.update(&[hand(at + DVec3::Y, 90.0, false)]);
        assert_eq!(g.world_from_object, kept, "let go");
    }

    /// Two hands scale about their midpoint by their distance's ratio; one hand then picks
    /// the volume up anew where it is.
    #[test]
    fn two_hands_scale_and_one_resumes_carrying() {
        let mut g = Grab::default();
        let (a, b) = (DVec3::new(-0.2, 0.0, 0.0), DVec3::new(0.2, 0.0, 0.0));
        g.update(&[hand(a, 0.0, true), hand(b, 0.0, true)]);
        g.update(&[hand(a * 2.0, 0.0, true), hand(b * 2.0, 0.0, true)]);
        let (s, _, t) = g.world_from_object.to_scale_rotation_translation();
        assert!((s - DVec3::splat(2.0)).length() < 1e-12 && t.length() < 1e-12, "{s} {t}");
        g.update(&[hand(a * 2.0, 0.0, true), None]);
        g.update(&[hand(a * 2.0 + DVec3::Z, 0.0, true), None]);
        let (s, _, t) = g.world_from_object.to_scale_rotation_translation();
        assert!((s - DVec3::splat(2.0)).length() < 1e-12 && (t - DVec3::Z).length() < 1e-12, "{s} {t}");
    }

    #[test]
    fn flystick_actions_fire_on_presses_not_while_held() {
        use super::super::super::tracker::Pose;
        let f = |buttons, jx, jy| {
            Some(Flystick {
                id: 0,
                pose: Some(Pose { position: DVec3::ZERO, rotation: glam::DMat3::IDENTITY }),
                buttons,
                joystick: [jx, jy],
            })
        };
        let mut input = ControllerInput::default();
        let mut all = vec![];
        for s in [f(0, 0.0, 0.0), f(2, 0.0, 0.0), f(2, 0.9, 0.0), f(3, 0.9, 0.0), f(1, 0.0, -0.8), f(0, -1.0, -0.8)] {
            let (hand, a) = input.update(s.map(Controller::from));
            all.extend(a);
            assert_eq!(hand.unwrap().grip, s.unwrap().pressed(0));
        }
        assert_eq!(all, vec![Action::NextTransferFunction, Action::Step(1), Action::Iso(-1), Action::Step(-1)]);
        assert!(input.update(None).0.is_none());
    }

    /// Two controllers (a headset's hands): both grips scale, a trigger on either hand cycles
    /// the transfer function once per press, the stick's y moves the iso level of an iso TF.
    #[test]
    fn two_controllers_scale_and_either_trigger_cycles() {
        let c = |x: f64, grip, trigger, sy| {
            Some(Controller {
                world_from_hand: Some(DMat4::from_translation(DVec3::new(x, 0.0, 0.0))),
                grip,
                trigger,
                stick: [0.0, sy],
            })
        };
        let mut h = Hands::new("ramp");
        h.update(&[c(-0.1, true, false, 0.0), c(0.1, true, false, 0.0)], DMat4::IDENTITY);
        h.update(&[c(-0.2, true, false, 0.0), c(0.2, true, false, 0.0)], DMat4::IDENTITY);
        let (s, _, _) = h.grab.world_from_object.to_scale_rotation_translation();
        assert!((s.x - 2.0).abs() < 1e-12, "{s}");
        let (tf, _) = h.update(&[c(-0.2, false, false, 0.0), c(0.2, false, true, 0.0)], DMat4::IDENTITY);
        assert_eq!(tf.as_deref(), Some("iso:0.3"));
        let (tf, _) = h.update(&[c(-0.2, false, false, 0.0), c(0.2, false, true, 0.0)], DMat4::IDENTITY);
        assert_eq!(tf, None, "held, not pressed again");
        let (tf, _) = h.update(&[c(-0.2, false, false, 0.9), None], DMat4::IDENTITY);
        assert_eq!(tf.as_deref(), Some("iso:0.35"));
        assert!(h.seen);
        let r = InteractionReport::of(&h.grab, &h.actions);
        assert_eq!((r.tf_changes, r.iso_changes), (1, 1));
    }
}
