//! Actions and scripted controllers.
//!
//! `VOXWARP_XR_HANDS=simple|touch` plugs in two controllers of that profile (Khronos simple
//! controller, Oculus Touch); unset, no controller is connected and every action is inactive.
//! Suggested bindings are checked against the profile's paths, as a conformant runtime does.
//!
//! The script, in seconds since the first frame. Its windows are long enough to be seen by a
//! display that runs at a few frames per second (lavapipe while the view moves). Both hands
//! start at rest, unrotated: the right at (0.12, −0.05, −0.55), the left at (−0.12, −0.05, −0.55).
//! - 0.5: right grab on (touch: squeeze 1.0; simple: select);
//! - 1.0: the right hand steps 0.06 m to +x (a tracking step: the next frame must show it);
//! - 1.2–1.8: the right hand turns 0 → 40° about its own +y;
//! - 2.0: right grab off; 2.3–2.8: right trigger (touch: trigger 1.0; simple: menu);
//! - 3.0–4.2: both grab; 3.4–4.0: each hand moves 0.05 m outwards (their span 0.30 → 0.40);
//! - touch only: 4.5–5.0 right thumbstick y = +1; 5.3–5.8 right thumbstick x = +1.

use super::{with, State};
use openxr_sys as xr;
use std::ffi::{c_char, CStr};
use xr::Handle as _;

pub const SIMPLE: &str = "/interaction_profiles/khr/simple_controller";
pub const TOUCH: &str = "/interaction_profiles/oculus/touch_controller";
/// Profiles this runtime knows: suggestions for the others are refused.
const KNOWN: [&str; 5] = [
    SIMPLE,
    TOUCH,
    "/interaction_profiles/valve/index_controller",
    "/interaction_profiles/htc/vive_controller",
    "/interaction_profiles/microsoft/motion_controller",
];

/// The Touch controller's components on both hands.
const TOUCH_BOTH: &[&str] = &[
    "input/squeeze/value",
    "input/trigger/value",
    "input/trigger/touch",
    "input/thumbstick",
    "input/thumbstick/x",
    "input/thumbstick/y",
    "input/thumbstick/click",
    "input/thumbstick/touch",
    "input/thumbrest/touch",
    "input/grip/pose",
    "input/aim/pose",
    "output/haptic",
];

/// Whether `c` (below `/user/hand/{left,right}`) is a component of `profile` on that hand.
fn has_component(profile: &str, right: bool, c: &str) -> bool {
    match profile {
        SIMPLE => ["input/select/click", "input/menu/click", "input/grip/pose", "input/aim/pose", "output/haptic"]
            .contains(&c),
        TOUCH => {
            let own: &[&str] = if right {
                &["input/a/click", "input/a/touch", "input/b/click", "input/b/touch", "input/system/click"]
            } else {
                &["input/x/click", "input/x/touch", "input/y/click", "input/y/touch", "input/menu/click"]
            };
            TOUCH_BOTH.contains(&c) || own.contains(&c)
        }
        _ => false,
    }
}

const HANDS: [&str; 2] = ["/user/hand/left", "/user/hand/right"];

struct Action {
    handle: u64,
    ty: xr::ActionType,
    subactions: Vec<u64>,
}

#[derive(Default)]
pub struct Input {
    /// Path strings; a path's value is its index + 1.
    paths: Vec<String>,
    sets: Vec<u64>,
    actions: Vec<Action>,
    /// (profile, action, binding path)
    bindings: Vec<(u64, u64, u64)>,
    attached: bool,
    /// (space, action, subaction path)
    spaces: Vec<(u64, u64, u64)>,
    /// Script time of this sync and the one before, ns.
    sync: [Option<i64>; 2],
    pub synced: u64,
}

/// One hand's scripted state.
#[derive(Clone, Copy, Default, PartialEq)]
struct Hand {
    position: [f32; 3],
    yaw: f32,
    grab: bool,
    trigger: bool,
    stick: [f32; 2],
}

fn script(hand: usize, t: f64, profile: &str) -> Hand {
    let ramp = |a: f64, b: f64| ((t - a) / (b - a)).clamp(0.0, 1.0) as f32;
    let within = |a: f64, b: f64| (a..b).contains(&t);
    let side = if hand == 1 { 1.0 } else { -1.0 };
    let mut h = Hand { position: [0.12 * side, -0.05, -0.55], ..Default::default() };
    h.position[0] += 0.05 * side * ramp(3.4, 4.0);
    if hand == 1 {
        h.position[0] += if t >= 1.0 { 0.06 } else { 0.0 };
        h.yaw = 40f32.to_radians() * ramp(1.2, 1.8);
        h.grab = within(0.5, 2.0);
        h.trigger = within(2.3, 2.8);
        if profile == TOUCH {
            h.stick = [if within(5.3, 5.8) { 1.0 } else { 0.0 }, if within(4.5, 5.0) { 1.0 } else { 0.0 }];
        }
    }
    h.grab |= within(3.0, 4.2);
    h
}

/// A scalar, vector or pose component's value: (float, vector, is pose).
fn component(h: &Hand, profile: &str, c: &str) -> Option<(f32, [f32; 2], bool)> {
    let b = |v: bool| v as u8 as f32;
    Some(match (profile, c) {
        (SIMPLE, "input/select/click") | (TOUCH, "input/squeeze/value") => (b(h.grab), [0.0; 2], false),
        (SIMPLE, "input/menu/click") | (TOUCH, "input/trigger/value") => (b(h.trigger), [0.0; 2], false),
        (TOUCH, "input/thumbstick") => (0.0, h.stick, false),
        (TOUCH, "input/thumbstick/x") => (h.stick[0], [0.0; 2], false),
        (TOUCH, "input/thumbstick/y") => (h.stick[1], [0.0; 2], false),
        (_, "input/grip/pose" | "input/aim/pose") => (0.0, [0.0; 2], true),
        (_, c) if c.starts_with("input/") => (0.0, [0.0; 2], false),
        _ => return None,
    })
}

pub fn profile() -> Option<&'static str> {
    match std::env::var("VOXWARP_XR_HANDS").ok()?.as_str() {
        "simple" => Some(SIMPLE),
        "touch" => Some(TOUCH),
        _ => None,
    }
}

impl Input {
    fn path(&self, p: u64) -> Option<&str> {
        self.paths.get((p as usize).wrapping_sub(1)).map(String::as_str)
    }

    fn intern(&mut self, s: &str) -> u64 {
        match self.paths.iter().position(|p| p == s) {
            Some(i) => i as u64 + 1,
            None => {
                self.paths.push(s.to_string());
                self.paths.len() as u64
            }
        }
    }

    /// The connected profile, when the app suggested bindings for it.
    fn bound_profile(&self) -> Option<&'static str> {
        let p = profile()?;
        self.bindings.iter().any(|b| self.path(b.0) == Some(p)).then_some(p)
    }

    pub fn bound(&self) -> Option<&'static str> {
        self.attached.then(|| self.bound_profile()).flatten()
    }

    /// The action's value for `sub` (NULL: either hand) at script time `t`: the float (or
    /// boolean as 0/1), the vector, and whether any binding is live.
    fn value(&self, action: u64, sub: u64, t: f64) -> (f32, [f32; 2], bool) {
        let (mut f, mut v, mut active) = (0f32, [0f32; 2], false);
        let Some(p) = self.bound() else { return (f, v, active) };
        for &(prof, a, binding) in &self.bindings {
            if a != action || self.path(prof) != Some(p) {
                continue;
            }
            let Some(path) = self.path(binding) else { continue };
            for (k, hand) in HANDS.iter().enumerate() {
                if sub != 0 && self.path(sub) != Some(hand) {
                    continue;
                }
                let Some(c) = path.strip_prefix(hand).and_then(|c| c.strip_prefix('/')) else { continue };
                if let Some((x, xy, _)) = component(&script(k, t, p), p, c) {
                    active = true;
                    f = f.max(x);
                    if xy[0].hypot(xy[1]) > v[0].hypot(v[1]) {
                        v = xy;
                    }
                }
            }
        }
        (f, v, active)
    }

    /// The pose of an action space at script time `t`, when its action is bound to a pose.
    fn locate(&self, space: u64, t: f64) -> Option<xr::Posef> {
        let &(_, action, sub) = self.spaces.iter().find(|s| s.0 == space)?;
        let p = self.bound()?;
        let hand = HANDS.iter().position(|h| self.path(sub) == Some(*h))?;
        let bound = self.bindings.iter().any(|&(prof, a, b)| {
            a == action && self.path(prof) == Some(p) && self.path(b).is_some_and(|s| s.ends_with("/pose"))
        });
        bound.then(|| {
            let h = script(hand, t, p);
            let (s, c) = ((h.yaw / 2.0).sin(), (h.yaw / 2.0).cos());
            xr::Posef {
                orientation: xr::Quaternionf { x: 0.0, y: s, z: 0.0, w: c },
                position: xr::Vector3f { x: h.position[0], y: h.position[1], z: h.position[2] },
            }
        })
    }
}

fn script_s(s: &State, t_ns: i64) -> f64 {
    (t_ns - s.origin_ns.unwrap_or(t_ns)) as f64 * 1e-9
}

unsafe fn name(p: *const c_char) -> String {
    if p.is_null() {
        return String::new();
    }
    CStr::from_ptr(p).to_string_lossy().into_owned()
}

/// Well-formed: absolute, no empty, `.` or `..` segments, lower-case letters, digits, `-_.`.
fn well_formed(p: &str) -> bool {
    p.starts_with('/')
        && !p.ends_with('/')
        && p[1..].split('/').all(|seg| {
            !seg.is_empty()
                && seg != "."
                && seg != ".."
                && seg.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b"-_.".contains(&b))
        })
}

pub unsafe extern "system" fn string_to_path(_i: xr::Instance, s: *const c_char, out: *mut xr::Path) -> xr::Result {
    let s = name(s);
    if !well_formed(&s) {
        return xr::Result::ERROR_PATH_FORMAT_INVALID;
    }
    with(|st| {
        *out = xr::Path::from_raw(st.input.intern(&s));
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

pub unsafe extern "system" fn path_to_string(
    _i: xr::Instance,
    path: xr::Path,
    cap: u32,
    count: *mut u32,
    buf: *mut c_char,
) -> xr::Result {
    with(|st| {
        let Some(s) = st.input.path(path.into_raw()) else { return xr::Result::ERROR_PATH_INVALID };
        let bytes: Vec<c_char> = s.bytes().chain(std::iter::once(0)).map(|b| b as c_char).collect();
        super::fill(cap, count, buf, &bytes)
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

pub unsafe extern "system" fn create_action_set(
    _i: xr::Instance,
    info: *const xr::ActionSetCreateInfo,
    out: *mut xr::ActionSet,
) -> xr::Result {
    let n = name((*info).action_set_name.as_ptr());
    if n.is_empty() || !well_formed(&format!("/{n}")) {
        return xr::Result::ERROR_PATH_FORMAT_INVALID;
    }
    with(|st| {
        let h = st.handle();
        st.input.sets.push(h);
        *out = xr::ActionSet::from_raw(h);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

pub unsafe extern "system" fn destroy_action_set(_set: xr::ActionSet) -> xr::Result {
    xr::Result::SUCCESS
}

pub unsafe extern "system" fn create_action(
    set: xr::ActionSet,
    info: *const xr::ActionCreateInfo,
    out: *mut xr::Action,
) -> xr::Result {
    let i = &*info;
    let subs: Vec<u64> =
        (0..i.count_subaction_paths as usize).map(|k| (*i.subaction_paths.add(k)).into_raw()).collect();
    with(|st| {
        if !st.input.sets.contains(&set.into_raw()) {
            return xr::Result::ERROR_HANDLE_INVALID;
        }
        if st.input.attached {
            return xr::Result::ERROR_ACTIONSETS_ALREADY_ATTACHED;
        }
        if subs.iter().any(|&p| !st.input.path(p).is_some_and(|s| s.starts_with("/user/"))) {
            return xr::Result::ERROR_PATH_UNSUPPORTED;
        }
        let h = st.handle();
        st.input.actions.push(Action { handle: h, ty: i.action_type, subactions: subs.clone() });
        *out = xr::Action::from_raw(h);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

pub unsafe extern "system" fn destroy_action(_action: xr::Action) -> xr::Result {
    xr::Result::SUCCESS
}

pub unsafe extern "system" fn suggest_bindings(
    _i: xr::Instance,
    info: *const xr::InteractionProfileSuggestedBinding,
) -> xr::Result {
    let i = &*info;
    with(|st| {
        if st.input.attached {
            return xr::Result::ERROR_ACTIONSETS_ALREADY_ATTACHED;
        }
        let Some(profile) = st.input.path(i.interaction_profile.into_raw()).map(str::to_string) else {
            return xr::Result::ERROR_PATH_INVALID;
        };
        if !KNOWN.contains(&profile.as_str()) {
            return xr::Result::ERROR_PATH_UNSUPPORTED;
        }
        let mut new = vec![];
        for k in 0..i.count_suggested_bindings as usize {
            let b = *i.suggested_bindings.add(k);
            let Some(path) = st.input.path(b.binding.into_raw()) else { return xr::Result::ERROR_PATH_INVALID };
            // The profiles this runtime emulates are checked path by path.
            let known = [SIMPLE, TOUCH].contains(&profile.as_str());
            let ok = HANDS.iter().enumerate().any(|(r, h)| {
                path.strip_prefix(h)
                    .and_then(|c| c.strip_prefix('/'))
                    .is_some_and(|c| !known || has_component(&profile, r == 1, c))
            });
            if !ok {
                st.fail(format!("binding {path} is not a path of {profile}"));
                return xr::Result::ERROR_PATH_UNSUPPORTED;
            }
            if !st.input.actions.iter().any(|a| a.handle == b.action.into_raw()) {
                return xr::Result::ERROR_HANDLE_INVALID;
            }
            new.push((i.interaction_profile.into_raw(), b.action.into_raw(), b.binding.into_raw()));
        }
        // A later suggestion for a profile replaces the earlier one.
        let p = i.interaction_profile.into_raw();
        st.input.bindings.retain(|b| b.0 != p);
        st.input.bindings.extend(new);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

pub unsafe extern "system" fn attach_action_sets(
    _s: xr::Session,
    info: *const xr::SessionActionSetsAttachInfo,
) -> xr::Result {
    with(|st| {
        if st.input.attached {
            return xr::Result::ERROR_ACTIONSETS_ALREADY_ATTACHED;
        }
        if (*info).count_action_sets == 0 {
            return xr::Result::ERROR_VALIDATION_FAILURE;
        }
        st.input.attached = true;
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

pub unsafe extern "system" fn sync_actions(_s: xr::Session, _info: *const xr::ActionsSyncInfo) -> xr::Result {
    with(|st| {
        if !st.input.attached {
            return xr::Result::ERROR_ACTIONSET_NOT_ATTACHED;
        }
        let now = st.now_ns();
        st.input.sync = [Some(now), st.input.sync[0]];
        st.input.synced += 1;
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

/// An action's value: the float (a boolean as 0/1), the vector, and whether a binding is live.
type Value = (f32, [f32; 2], bool);
/// The value at the sync before: the float and the vector.
type Prev = (f32, [f32; 2]);

/// The value at this sync and the last one, after the checks every xrGetActionState* makes.
fn state_of(
    st: &mut State,
    info: &xr::ActionStateGetInfo,
    ty: xr::ActionType,
) -> Result<(Value, Prev, i64), xr::Result> {
    if !st.input.attached {
        return Err(xr::Result::ERROR_ACTIONSET_NOT_ATTACHED);
    }
    let (a, sub) = (info.action.into_raw(), info.subaction_path.into_raw());
    let Some(action) = st.input.actions.iter().find(|x| x.handle == a) else {
        return Err(xr::Result::ERROR_HANDLE_INVALID);
    };
    if action.ty != ty {
        st.fail(format!("action {a} is {:?}, read as {ty:?}", action.ty));
        return Err(xr::Result::ERROR_ACTION_TYPE_MISMATCH);
    }
    if sub != 0 && !action.subactions.contains(&sub) {
        return Err(xr::Result::ERROR_PATH_UNSUPPORTED);
    }
    let Some(now) = st.input.sync[0] else { return Ok(((0.0, [0.0; 2], false), (0.0, [0.0; 2]), 0)) };
    let t = script_s(st, now);
    let before = st.input.sync[1].map_or(t, |b| script_s(st, b));
    let cur = st.input.value(a, sub, t);
    let (f0, v0, _) = st.input.value(a, sub, before);
    Ok((cur, (f0, v0), now))
}

/// Checks `info` against `ty`, then lets `write` fill the caller's state struct from the value
/// at this sync and the last one.
unsafe fn get_state<S>(
    info: *const xr::ActionStateGetInfo,
    ty: xr::ActionType,
    out: *mut S,
    write: impl FnOnce(&mut S, Value, Prev, xr::Time),
) -> xr::Result {
    with(|st| match state_of(st, &*info, ty) {
        Ok((cur, prev, t)) => {
            write(&mut *out, cur, prev, xr::Time::from_nanos(t));
            xr::Result::SUCCESS
        }
        Err(e) => e,
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

pub unsafe extern "system" fn get_boolean(
    _s: xr::Session,
    info: *const xr::ActionStateGetInfo,
    out: *mut xr::ActionStateBoolean,
) -> xr::Result {
    get_state(info, xr::ActionType::BOOLEAN_INPUT, out, |o, (f, _, active), (f0, _), t| {
        let (b, b0) = (f > 0.5, f0 > 0.5);
        (o.current_state, o.changed_since_last_sync) = (b.into(), (b != b0).into());
        (o.last_change_time, o.is_active) = (t, active.into());
    })
}

pub unsafe extern "system" fn get_float(
    _s: xr::Session,
    info: *const xr::ActionStateGetInfo,
    out: *mut xr::ActionStateFloat,
) -> xr::Result {
    get_state(info, xr::ActionType::FLOAT_INPUT, out, |o, (f, _, active), (f0, _), t| {
        (o.current_state, o.changed_since_last_sync) = (f, (f != f0).into());
        (o.last_change_time, o.is_active) = (t, active.into());
    })
}

pub unsafe extern "system" fn get_vector2f(
    _s: xr::Session,
    info: *const xr::ActionStateGetInfo,
    out: *mut xr::ActionStateVector2f,
) -> xr::Result {
    get_state(info, xr::ActionType::VECTOR2F_INPUT, out, |o, (_, v, active), (_, v0), t| {
        o.current_state = xr::Vector2f { x: v[0], y: v[1] };
        o.changed_since_last_sync = (v != v0).into();
        (o.last_change_time, o.is_active) = (t, active.into());
    })
}

pub unsafe extern "system" fn get_pose(
    _s: xr::Session,
    info: *const xr::ActionStateGetInfo,
    out: *mut xr::ActionStatePose,
) -> xr::Result {
    get_state(info, xr::ActionType::POSE_INPUT, out, |o, (_, _, active), _, _| o.is_active = active.into())
}

pub unsafe extern "system" fn create_action_space(
    _s: xr::Session,
    info: *const xr::ActionSpaceCreateInfo,
    out: *mut xr::Space,
) -> xr::Result {
    let i = &*info;
    with(|st| {
        let (a, sub) = (i.action.into_raw(), i.subaction_path.into_raw());
        let Some(action) = st.input.actions.iter().find(|x| x.handle == a) else {
            return xr::Result::ERROR_HANDLE_INVALID;
        };
        if action.ty != xr::ActionType::POSE_INPUT {
            return xr::Result::ERROR_ACTION_TYPE_MISMATCH;
        }
        if sub != 0 && !action.subactions.contains(&sub) {
            return xr::Result::ERROR_PATH_UNSUPPORTED;
        }
        let h = st.handle();
        st.input.spaces.push((h, a, sub));
        *out = xr::Space::from_raw(h);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

/// Action spaces against the (identity) reference space; a reference space is at the origin.
pub unsafe extern "system" fn locate_space(
    space: xr::Space,
    _base: xr::Space,
    time: xr::Time,
    out: *mut xr::SpaceLocation,
) -> xr::Result {
    with(|st| {
        let o = &mut *out;
        let is_action = st.input.spaces.iter().any(|s| s.0 == space.into_raw());
        let pose = if is_action {
            st.input.locate(space.into_raw(), script_s(st, time.as_nanos()))
        } else {
            Some(xr::Posef::IDENTITY)
        };
        match pose {
            Some(p) => {
                o.pose = p;
                o.location_flags = xr::SpaceLocationFlags::ORIENTATION_VALID
                    | xr::SpaceLocationFlags::POSITION_VALID
                    | xr::SpaceLocationFlags::ORIENTATION_TRACKED
                    | xr::SpaceLocationFlags::POSITION_TRACKED;
            }
            None => {
                o.pose = xr::Posef::IDENTITY;
                o.location_flags = xr::SpaceLocationFlags::EMPTY;
            }
        }
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}

pub unsafe extern "system" fn current_interaction_profile(
    _s: xr::Session,
    user: xr::Path,
    out: *mut xr::InteractionProfileState,
) -> xr::Result {
    with(|st| {
        if !st.input.attached {
            return xr::Result::ERROR_ACTIONSET_NOT_ATTACHED;
        }
        if !HANDS.iter().any(|h| st.input.path(user.into_raw()) == Some(*h)) {
            return xr::Result::ERROR_PATH_UNSUPPORTED;
        }
        let p = st.input.bound().map_or(0, |p| st.input.intern(p));
        (*out).interaction_profile = xr::Path::from_raw(p);
        xr::Result::SUCCESS
    })
    .unwrap_or(xr::Result::ERROR_HANDLE_INVALID)
}
