//! Views, projections and viewports. All of it is f64: the f32 hand-off happens once, in
//! [`crate::warp`], after the whole chain is composed.

use glam::{DMat4, DVec2, DVec3, DVec4};
use serde::{Deserialize, Serialize};

/// A viewport in window coordinates: `l`, `b` are its left and bottom edges, `w`, `h` its size.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Viewport {
    pub l: f64,
    pub b: f64,
    pub w: f64,
    pub h: f64,
}

impl Viewport {
    /// A `width`×`height` viewport at the origin.
    pub fn new(width: u32, height: u32) -> Self {
        Self { l: 0.0, b: 0.0, w: width as f64, h: height as f64 }
    }

    pub fn width(&self) -> u32 {
        self.w as u32
    }

    /// The same view through `s` times fewer pixels per side (at least one): what a server
    /// renders when the link can't carry full resolution. Offsets scale with the sides, so the
    /// mapping to normalized device coordinates stays the same.
    pub fn scaled(&self, s: f64) -> Self {
        if s >= 1.0 || !s.is_finite() || s <= 0.0 {
            return *self;
        }
        self.resized(s)
    }

    /// `s` times the pixels per side (at least one), offsets scaled with the sides.
    fn resized(&self, s: f64) -> Self {
        let (w, h) = ((self.w * s).round().max(1.0), (self.h * s).round().max(1.0));
        Self { l: self.l * w / self.w, b: self.b * h / self.h, w, h }
    }

    pub fn height(&self) -> u32 {
        self.h as u32
    }

    /// The same view through `s` times more pixels per side (`s` from 1 to 4; anything else
    /// keeps it): a frame rendered denser than the display shows it, so the warp resamples a
    /// finer grid. Offsets scale with the sides, as in [`Self::scaled`].
    pub fn denser(&self, s: f64) -> Self {
        if !(1.0..=4.0).contains(&s) {
            return *self;
        }
        self.resized(s)
    }

    pub fn aspect(&self) -> f64 {
        self.w / self.h
    }

    /// Window coordinates of the centre of the pixel in image column `col`, row `row` (row 0 on top).
    #[inline]
    pub fn pixel_center(&self, col: u32, row: u32) -> DVec2 {
        DVec2::new(self.l + col as f64 + 0.5, self.b + self.h - row as f64 - 0.5)
    }

    /// Normalized device coordinates of a window position: x_ndc = 2(x_win − l)/w − 1.
    #[inline]
    pub fn window_to_ndc(&self, win: DVec2) -> DVec2 {
        DVec2::new(2.0 * (win.x - self.l) / self.w - 1.0, 2.0 * (win.y - self.b) / self.h - 1.0)
    }

    /// The image pixel (column, row) that contains a window position, if it lies inside.
    #[inline]
    pub fn window_to_pixel(&self, win: DVec2) -> Option<(u32, u32)> {
        let cx = (win.x - self.l).floor();
        let ry = (self.b + self.h - win.y).floor();
        if cx >= 0.0 && ry >= 0.0 && cx < self.w && ry < self.h {
            Some((cx as u32, ry as u32))
        } else {
            None
        }
    }
}

/// A field of view as four angles in radians, as in OpenXR's `XrFovf`: `left` and `down` are
/// usually negative.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Fov {
    pub left: f64,
    pub right: f64,
    pub up: f64,
    pub down: f64,
}

impl Fov {
    /// A symmetric fov with vertical angle `fovy` and the given aspect ratio.
    pub fn symmetric(fovy: f64, aspect: f64) -> Self {
        let ty = (fovy * 0.5).tan();
        let tx = ty * aspect;
        Self { left: -tx.atan(), right: tx.atan(), up: ty.atan(), down: -ty.atan() }
    }
}

/// Symmetric perspective projection, NDC z ∈ [0, 1].
pub fn perspective(fovy: f64, aspect: f64, near: f64, far: f64) -> DMat4 {
    glam::dcamera::rh::proj::directx::perspective(fovy, aspect, near, far)
}

/// Off-axis projection from four tangent angles (an OpenXR fov).
pub fn off_axis_from_fov(fov: Fov, near: f64, far: f64) -> DMat4 {
    glam::dcamera::rh::proj::directx::frustum(
        near * fov.left.tan(),
        near * fov.right.tan(),
        near * fov.down.tan(),
        near * fov.up.tan(),
        near,
        far,
    )
}

/// Kooima's generalized perspective projection for a planar screen: `pa`, `pb`, `pc` are its
/// lower-left, lower-right and upper-left corners and `eye` the tracked eye, all in one space.
/// Returns `(view, projection)`: the view looks along the screen normal, so the projection is a
/// plain off-axis frustum.
pub fn off_axis_from_screen(pa: DVec3, pb: DVec3, pc: DVec3, eye: DVec3, near: f64, far: f64) -> (DMat4, DMat4) {
    let vr = (pb - pa).normalize();
    let vu = (pc - pa).normalize();
    let vn = vr.cross(vu).normalize();
    let va = pa - eye;
    let vb = pb - eye;
    let vc = pc - eye;
    let dist = -va.dot(vn);
    let s = near / dist;
    let proj = glam::dcamera::rh::proj::directx::frustum(
        vr.dot(va) * s,
        vr.dot(vb) * s,
        vu.dot(va) * s,
        vu.dot(vc) * s,
        near,
        far,
    );
    let rot = DMat4::from_cols(
        DVec4::new(vr.x, vu.x, vn.x, 0.0),
        DVec4::new(vr.y, vu.y, vn.y, 0.0),
        DVec4::new(vr.z, vu.z, vn.z, 0.0),
        DVec4::W,
    );
    (rot * DMat4::from_translation(-eye), proj)
}

pub fn look_at(eye: DVec3, center: DVec3, up: DVec3) -> DMat4 {
    glam::dcamera::rh::view::look_at_mat4(eye, center, up)
}

/// One eye's view of the scene: the model-view (object → eye), the projection and the viewport.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub view: DMat4,
    pub proj: DMat4,
    pub viewport: Viewport,
}

impl Camera {
    /// A "view all" orbit camera around a bounding sphere of `radius` at the origin: the sphere
    /// fills the vertical fov at `distance_scale` = 1. Angles are in degrees; yaw turns about +y,
    /// pitch about the camera's x axis, roll about its view axis.
    pub fn orbit(
        radius: f64,
        yaw_deg: f64,
        pitch_deg: f64,
        roll_deg: f64,
        distance_scale: f64,
        fovy_deg: f64,
        viewport: Viewport,
    ) -> Self {
        let fovy = fovy_deg.to_radians();
        let distance = radius / (fovy * 0.5).sin() * distance_scale;
        let rot = DMat4::from_rotation_z(roll_deg.to_radians())
            * DMat4::from_rotation_x(pitch_deg.to_radians())
            * DMat4::from_rotation_y(-yaw_deg.to_radians());
        let view = DMat4::from_translation(DVec3::new(0.0, 0.0, -distance)) * rot;
        let (near, far) = Self::clip_planes(distance, radius);
        Self { view, proj: perspective(fovy, viewport.aspect(), near, far), viewport }
    }

    /// Near and far planes that enclose a sphere of `radius` seen from `distance`; the near plane
    /// stays positive when the camera is inside the sphere.
    pub fn clip_planes(distance: f64, radius: f64) -> (f64, f64) {
        let near = ((distance - radius) * 0.9).max(radius * 0.01);
        (near, distance + radius * 1.1)
    }

    pub fn view_proj(&self) -> DMat4 {
        self.proj * self.view
    }

    /// The eye position in object space.
    pub fn eye_position(&self) -> DVec3 {
        self.view.inverse().transform_point3(DVec3::ZERO)
    }

    /// Ray setup of thesis Algorithm 2: the object-space origin on the near plane and the unit
    /// direction through a window position.
    pub fn ray_through(&self, inv_view_proj: &DMat4, win: DVec2) -> (DVec3, DVec3) {
        let ndc = self.viewport.window_to_ndc(win);
        let o = inv_view_proj.project_point3(DVec3::new(ndc.x, ndc.y, 0.0));
        let f = inv_view_proj.project_point3(DVec3::new(ndc.x, ndc.y, 1.0));
        (o, (f - o).normalize())
    }

    /// Window position (x, y, z) of an object-space point, or `None` behind the eye.
    pub fn project(&self, p: DVec3) -> Option<DVec3> {
        let clip = self.view_proj() * p.extend(1.0);
        if clip.w <= 0.0 {
            return None;
        }
        let ndc = clip.truncate() / clip.w;
        let vp = &self.viewport;
        Some(DVec3::new(vp.l + (ndc.x + 1.0) * 0.5 * vp.w, vp.b + (ndc.y + 1.0) * 0.5 * vp.h, ndc.z))
    }
}

impl Camera {
    /// The frustum's tangents at unit distance (left, right, bottom, top) and its near and far
    /// planes, read back from the projection (any perspective frustum, off-axis included).
    pub fn frustum(&self) -> ([f64; 4], f64, f64) {
        let inv = self.proj.inverse();
        let at = |x: f64, y: f64, z: f64| inv.project_point3(DVec3::new(x, y, z));
        let (lb, rt) = (at(-1.0, -1.0, 0.0), at(1.0, 1.0, 0.0));
        let near = -lb.z;
        ([lb.x / near, rt.x / near, lb.y / near, rt.y / near], near, -at(0.0, 0.0, 1.0).z)
    }

    /// The same eye with its field of view widened by at least `deg` on every side (a guard
    /// band): whole pixels at the same pitch are added to each side, so the display's pixel
    /// grid is part of the frame's and a frame at an unchanged pose warps onto it without
    /// resampling. A target inside the old frustum stays inside the frame for any turn of less
    /// than `deg`.
    pub fn with_guard_band(&self, deg: f64) -> Camera {
        if deg <= 0.0 {
            return *self;
        }
        let ([l, r, b, t], near, far) = self.frustum();
        let vp = &self.viewport;
        let (px, py) = ((r - l) / vp.w, (t - b) / vp.h);
        let g = deg.to_radians();
        // Pixels to add beyond tangent `tan` (side `dir`) for `g` more; each side short of 90°,
        // where a tangent has no finite frustum.
        let pixels = |tan: f64, dir: f64, pitch: f64| {
            let wide = (tan.atan() + dir * g).clamp(-1.45, 1.45).tan();
            ((wide - tan).abs() / pitch).ceil().min(8192.0)
        };
        let (kl, kr) = (pixels(l, -1.0, px), pixels(r, 1.0, px));
        let (kb, kt) = (pixels(b, -1.0, py), pixels(t, 1.0, py));
        let (l2, r2, b2, t2) = (l - kl * px, r + kr * px, b - kb * py, t + kt * py);
        let proj = glam::dcamera::rh::proj::directx::frustum(l2 * near, r2 * near, b2 * near, t2 * near, near, far);
        let viewport = Viewport { l: 0.0, b: 0.0, w: vp.w + kl + kr, h: vp.h + kb + kt };
        Camera { view: self.view, proj, viewport }
    }
}

/// The pixels of a frame that hold content: columns `x0..x1`, rows `y0..y1` (row 0 on top),
/// as the wire's crop sends them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ContentRect {
    pub x0: u32,
    pub x1: u32,
    pub y0: u32,
    pub y1: u32,
}

impl Camera {
    /// How far, in degrees, the content `rect` of a frame rendered with this camera reaches
    /// beyond `display`'s frustum on its worst side: negative when it stays that far inside
    /// every edge. Each frustum in its own eye space: the turn between the two poses is the
    /// caller's to add. `None` where the frame cannot tell: no content, or content touching the
    /// frame's own border (it may go on beyond what was rendered).
    pub fn content_overhang_deg(&self, rect: ContentRect, display: &Camera) -> Option<f64> {
        let (w, h) = (self.viewport.w, self.viewport.h);
        let ContentRect { x0, x1, y0, y1 } = rect;
        let touches = x0 == 0 || y0 == 0 || x1 as f64 >= w || y1 as f64 >= h;
        if x0 >= x1 || y0 >= y1 || touches {
            return None;
        }
        let ([l, r, b, t], _, _) = self.frustum();
        let column = |x: u32| (l + (r - l) * x as f64 / w).atan();
        let row = |y: u32| (t - (t - b) * y as f64 / h).atan();
        let ([dl, dr, db, dt], _, _) = display.frustum();
        let sides = [dl.atan() - column(x0), column(x1) - dr.atan(), db.atan() - row(y1), row(y0) - dt.atan()];
        Some(sides.into_iter().fold(f64::NEG_INFINITY, f64::max).to_degrees())
    }
}

/// How much wider than the display a request's field of view is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GuardBand {
    /// A fixed margin, degrees on every side (0 = none).
    Deg(f64),
    /// The measured angular speed × latency, but only as far as content reaches past the
    /// display's edge; rounded up to whole degrees and capped at [`GuardBand::AUTO_CAP_DEG`]
    /// (whole degrees, so the frame size changes seldom: each change makes the display's source
    /// buffers again).
    Auto,
}

impl GuardBand {
    pub const AUTO_CAP_DEG: f64 = 10.0;

    /// The margin for a pose turning at `speed_deg_s` over `latency_ms`, where the newest
    /// frame's content reaches `overhang_deg` past the display's edge
    /// ([`Camera::content_overhang_deg`]; `None`: unknown).
    ///
    /// A band only helps where there is content beyond the display's edge: a frame whose
    /// frustum holds the whole volume already has everything any turn can show, bar
    /// disocclusions. Until the next request the head turns by up to speed × latency (the
    /// newest frame's pose is about a latency old), so content `o` degrees past the edge now
    /// may be `o + speed × latency` past it then, and the band never needs to exceed the turn
    /// itself: auto is `clamp(o + speed × latency, 0, speed × latency)`. Unknown content gets
    /// the whole turn.
    pub fn margin_deg(self, speed_deg_s: f64, latency_ms: f64, overhang_deg: Option<f64>) -> f64 {
        match self {
            GuardBand::Deg(d) => d,
            GuardBand::Auto => {
                let turn = (speed_deg_s * latency_ms * 1e-3).max(0.0);
                let needed = overhang_deg.map_or(turn, |o| (o + turn).clamp(0.0, turn));
                needed.ceil().clamp(0.0, Self::AUTO_CAP_DEG)
            }
        }
    }
}

impl std::str::FromStr for GuardBand {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "off" => Ok(Self::Deg(0.0)),
            _ => match s.parse::<f64>() {
                Ok(v) if (0.0..=30.0).contains(&v) => Ok(Self::Deg(v)),
                _ => Err(format!("--guard-band '{s}' must be auto, off or a margin of 0..=30 degrees")),
            },
        }
    }
}

/// A planar projection screen (a powerwall), in tracker space: lower-left, lower-right and
/// upper-left corners, and its resolution.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Screen {
    pub lower_left: DVec3,
    pub lower_right: DVec3,
    pub upper_left: DVec3,
    pub width: u32,
    pub height: u32,
}

impl Screen {
    /// The head-tracked off-axis camera of an eye at `eye` (tracker space). `model` maps the
    /// volume's object space into tracker space.
    pub fn camera(&self, eye: DVec3, model: DMat4, near: f64, far: f64) -> Camera {
        let (view, proj) = off_axis_from_screen(self.lower_left, self.lower_right, self.upper_left, eye, near, far);
        Camera { view: view * model, proj, viewport: Viewport::new(self.width, self.height) }
    }
}

/// The two eyes of a head at `head` whose right-pointing axis is `right`, `separation` apart.
pub fn eye_positions(head: DVec3, right: DVec3, separation: f64) -> (DVec3, DVec3) {
    let half = right.normalize() * (separation * 0.5);
    (head - half, head + half)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DMat3;

    /// A 4 m × 2 m wall in the z = 0 plane, eye 2 m in front of a point 1 m right of centre and
    /// 0.5 m up: by hand, the frustum at the near plane n is l = (−2 − 1)·n/2, r = (2 − 1)·n/2,
    /// b = (−1 − 0.5)·n/2, t = (1 − 0.5)·n/2, and the view is a pure translation by −eye.
    #[test]
    fn off_axis_projection_from_known_corners_matches_the_hand_derived_matrix() {
        let s = Screen {
            lower_left: DVec3::new(-2.0, -1.0, 0.0),
            lower_right: DVec3::new(2.0, -1.0, 0.0),
            upper_left: DVec3::new(-2.0, 1.0, 0.0),
            width: 1920,
            height: 960,
        };
        let eye = DVec3::new(1.0, 0.5, 2.0);
        let (n, f) = (0.1, 100.0);
        let cam = s.camera(eye, DMat4::IDENTITY, n, f);
        let (l, r, b, t) = (-3.0 * n / 2.0, 1.0 * n / 2.0, -1.5 * n / 2.0, 0.5 * n / 2.0);
        // The 0..1-depth off-axis frustum, written out.
        let hand = DMat4::from_cols(
            DVec4::new(2.0 * n / (r - l), 0.0, 0.0, 0.0),
            DVec4::new(0.0, 2.0 * n / (t - b), 0.0, 0.0),
            DVec4::new((r + l) / (r - l), (t + b) / (t - b), f / (n - f), -1.0),
            DVec4::new(0.0, 0.0, n * f / (n - f), 0.0),
        );
        assert!(cam.proj.abs_diff_eq(hand, 1e-12), "{:?}\n{:?}", cam.proj, hand);
        assert!(cam.view.abs_diff_eq(DMat4::from_translation(-eye), 1e-12));
        // The screen's corners land on the corners of NDC, on the wall plane.
        let corner = |p: DVec3| cam.view_proj().project_point3(p);
        assert!(corner(s.lower_left).truncate().abs_diff_eq(glam::DVec2::new(-1.0, -1.0), 1e-12));
        assert!(corner(s.upper_left).truncate().abs_diff_eq(glam::DVec2::new(-1.0, 1.0), 1e-12));
        assert!(corner(s.lower_right).truncate().abs_diff_eq(glam::DVec2::new(1.0, -1.0), 1e-12));
    }

    #[test]
    fn the_two_eyes_differ_by_the_separation_along_the_head_x_axis() {
        let s = Screen {
            lower_left: DVec3::new(-1.5, 0.0, -1.0),
            lower_right: DVec3::new(1.5, 0.0, -1.0),
            upper_left: DVec3::new(-1.5, 2.0, -1.0),
            width: 1600,
            height: 1000,
        };
        let head = DVec3::new(0.2, 1.6, 1.5);
        let right = DMat3::from_rotation_y(0.3) * DVec3::X; // the head turned 17° left
        let sep = 0.064;
        let (le, re) = eye_positions(head, right, sep);
        let (cl, cr) = (s.camera(le, DMat4::IDENTITY, 0.05, 50.0), s.camera(re, DMat4::IDENTITY, 0.05, 50.0));
        // The view matrices share the screen's rotation; the eyes they put at the origin are
        // `sep` apart along the head's x axis.
        let (pl, pr) =
            (cl.view.inverse().transform_point3(DVec3::ZERO), cr.view.inverse().transform_point3(DVec3::ZERO));
        assert!((pr - pl - right.normalize() * sep).length() < 1e-12);
        assert!(((pr - pl).length() - sep).abs() < 1e-12);
        let rot = |m: DMat4| DMat3::from_mat4(m);
        assert!(rot(cl.view).abs_diff_eq(rot(cr.view), 1e-12));
    }

    /// A display 90° high and 2:1 (tangents ±2 across, ±1 up), 200 × 100 pixels.
    fn display() -> Camera {
        Camera {
            view: DMat4::IDENTITY,
            proj: perspective(90f64.to_radians(), 2.0, 0.1, 10.0),
            viewport: Viewport::new(200, 100),
        }
    }

    /// By hand: columns 50..150 of the display's 200 span tangents ±1 (45°) against its edges at
    /// atan 2 = 63.43°, rows 25..75 span ±0.5 (26.57°) against 45°: 18.43° inside at worst. The
    /// same content seen through a frame 5° wider (the guard band's whole pixels) gives the same
    /// answer, and content in the band reaches past the edge by the band's angle.
    #[test]
    fn content_overhang_is_the_angle_past_the_displays_worst_edge() {
        let d = display();
        let inside = d.content_overhang_deg(ContentRect { x0: 50, x1: 150, y0: 25, y1: 75 }, &d).unwrap();
        let by_hand = (45f64 - 2f64.atan().to_degrees()).max(26.565051177077986 - 45.0);
        assert!((inside - by_hand).abs() < 1e-9, "{inside} against {by_hand}");
        let wide = d.with_guard_band(5.0);
        let (kx, ky) = ((wide.viewport.w - 200.0) as u32 / 2, (wide.viewport.h - 100.0) as u32 / 2);
        let same = ContentRect { x0: 50 + kx, x1: 150 + kx, y0: 25 + ky, y1: 75 + ky };
        let o = wide.content_overhang_deg(same, &d).unwrap();
        assert!((o - by_hand).abs() < 1e-9, "{o} against {by_hand}");
        // Content from the band's first row down: past the top edge by the band, which is at
        // least 5° and less than 5° plus a pixel's angle there (0.29°).
        let past = ContentRect { x0: 50 + kx, x1: 150 + kx, y0: 1, y1: 75 + ky };
        let top = wide.content_overhang_deg(past, &d).unwrap();
        let pixel = (1.0f64 + 0.02).atan().to_degrees() - 45.0;
        assert!(top >= 5.0 - 0.3 && top < 5.0 + pixel, "{top}");
        // Content on the frame's border, or none: the frame cannot tell.
        for r in [ContentRect { x0: 0, x1: 150, y0: 25, y1: 75 }, ContentRect { x0: 50, x1: 150, y0: 25, y1: 100 }] {
            assert_eq!(d.content_overhang_deg(r, &d), None, "{r:?}");
        }
        assert_eq!(d.content_overhang_deg(ContentRect { x0: 60, x1: 60, y0: 25, y1: 75 }, &d), None);
    }

    /// Auto is the turn (speed × latency) only as far as content can reach past the edge by
    /// then, in whole degrees, capped; fixed margins ignore both.
    #[test]
    fn the_auto_guard_band_covers_the_turn_only_where_content_reaches() {
        let auto = |o| GuardBand::Auto.margin_deg(30.0, 150.0, o); // a 4.5° turn
        assert_eq!(auto(None), 5.0);
        assert_eq!(auto(Some(-18.4)), 0.0, "content 18° inside stays inside a 4.5° turn");
        assert_eq!(auto(Some(-2.0)), 3.0, "2° inside: 2.5° of the turn can show what is past the edge");
        assert_eq!(auto(Some(1.0)), 5.0, "past the edge already: the whole turn");
        assert_eq!(GuardBand::Auto.margin_deg(300.0, 150.0, Some(3.0)), GuardBand::AUTO_CAP_DEG);
        assert_eq!(GuardBand::Auto.margin_deg(0.0, 150.0, None), 0.0, "a still head needs none");
        assert_eq!(GuardBand::Deg(7.0).margin_deg(30.0, 150.0, Some(-18.4)), 7.0);
    }
}
