//! Head tracking: ART DTrack's ASCII output, the common format on tracked powerwalls, over UDP
//! or from a recorded trace file.
//!
//! A DTrack datagram holds lines; the `6d` line lists standard bodies:
//! `6d N [id quality][sx sy sz eta theta phi][b0 … b8]`, position in mm, b0…b8 the rotation
//! matrix column by column. A malformed line is an error for that line only.

use glam::{DMat3, DVec3};
use std::net::UdpSocket;
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Metres, tracker space.
    pub position: DVec3,
    pub rotation: DMat3,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DtrackError {
    #[error("not a 6d line")]
    NotSixD,
    #[error("malformed 6d line: {0}")]
    Malformed(String),
}

/// The numbers of each `[…]` group of a DTrack line's body list; `None` if one does not parse.
fn bracket_groups(list: &str) -> Option<Vec<Vec<f64>>> {
    list.split('[')
        .skip(1)
        .map(|g| g.trim_end().trim_end_matches(']').split_whitespace().map(|v| v.parse().ok()).collect())
        .collect()
}

/// Bodies of one `6d` line: (id, quality, pose).
pub fn parse_6d(line: &str) -> Result<Vec<(u32, f64, Pose)>, DtrackError> {
    let rest = line.trim().strip_prefix("6d").filter(|r| r.is_empty() || r.starts_with(char::is_whitespace));
    let rest = rest.ok_or(DtrackError::NotSixD)?;
    let bad = |m: &str| DtrackError::Malformed(format!("{m} in '{}'", line.trim()));
    let mut parts = rest.trim_start().splitn(2, char::is_whitespace);
    let n: usize = parts.next().and_then(|s| s.parse().ok()).ok_or_else(|| bad("no body count"))?;
    if n > 64 {
        return Err(bad("more than 64 bodies"));
    }
    let groups = bracket_groups(parts.next().unwrap_or("")).ok_or_else(|| bad("a number that does not parse"))?;
    if groups.len() != 3 * n {
        return Err(bad(&format!("{} bracket groups for {n} bodies", groups.len())));
    }
    let mut bodies = Vec::with_capacity(n);
    for b in groups.chunks(3) {
        let ([id, q], [x, y, z, ..], m) = (&b[0][..], &b[1][..], &b[2][..]) else {
            return Err(bad("a body needs [id q][x y z η θ φ][9 matrix values]"));
        };
        if b[1].len() != 6 || m.len() != 9 || !m.iter().chain(&b[1]).all(|v| v.is_finite()) {
            return Err(bad("a body needs [id q][x y z η θ φ][9 matrix values]"));
        }
        let rotation = DMat3::from_cols_array(&[m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]]);
        bodies.push((*id as u32, *q, Pose { position: DVec3::new(*x, *y, *z) * 1e-3, rotation }));
    }
    Ok(bodies)
}

/// The pose of `body` in a datagram, if it is tracked (quality > 0). Malformed `6d` lines are
/// logged and skipped; other line kinds are ignored.
pub fn body_in_datagram(text: &str, body: u32) -> Option<Pose> {
    let mut found = None;
    for line in text.lines().filter(|l| l.split_whitespace().next() == Some("6d")) {
        match parse_6d(line) {
            Ok(bodies) => {
                if let Some((_, _, p)) = bodies.into_iter().find(|(id, q, _)| *id == body && *q > 0.0) {
                    found = Some(p);
                }
            }
            Err(e) => tracing::warn!("tracker: skipping {e}"),
        }
    }
    found
}

/// A Flystick (ART's tracked pointing device) from a DTrack `6df2` line:
/// `6df2 DEFINED N [id qu nbt nct][sx sy sz][b0 … b8][bt… ct…]`, with the button states as
/// ⌈nbt/32⌉ integer bit masks and nct controller values in [−1, 1] (a Flystick2: buttons 0–5,
/// the joystick's x and y).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Flystick {
    pub id: u32,
    /// `None` while untracked (quality 0); the buttons still report.
    pub pose: Option<Pose>,
    /// Button k pressed: bit k (the first 32 buttons).
    pub buttons: u32,
    pub joystick: [f64; 2],
}

impl Flystick {
    pub fn pressed(&self, button: u32) -> bool {
        button < 32 && self.buttons & (1 << button) != 0
    }
}

/// The Flysticks of one `6df2` line.
pub fn parse_6df2(line: &str) -> Result<Vec<Flystick>, DtrackError> {
    let rest = line.trim().strip_prefix("6df2").ok_or(DtrackError::NotSixD)?;
    let bad = |m: &str| DtrackError::Malformed(format!("{m} in '{}'", line.trim()));
    let mut head = rest.trim_start().splitn(3, char::is_whitespace);
    let _defined: usize = head.next().and_then(|s| s.parse().ok()).ok_or_else(|| bad("no flystick count"))?;
    let n: usize = head.next().and_then(|s| s.parse().ok()).ok_or_else(|| bad("no flystick count"))?;
    if n > 16 {
        return Err(bad("more than 16 flysticks"));
    }
    let groups = bracket_groups(head.next().unwrap_or("")).ok_or_else(|| bad("a number that does not parse"))?;
    if groups.len() != 4 * n || groups.iter().flatten().any(|v| !v.is_finite()) {
        return Err(bad(&format!("{} bracket groups for {n} flysticks (4 each)", groups.len())));
    }
    let mut out = Vec::with_capacity(n);
    for g in groups.chunks(4) {
        let ([id, q, nbt, nct], [x, y, z], m) = (&g[0][..], &g[1][..], &g[2][..]) else {
            return Err(bad("a flystick needs [id qu nbt nct][x y z][9 matrix values][buttons controllers]"));
        };
        let (nbt, nct) = (*nbt as usize, *nct as usize);
        let words = nbt.div_ceil(32);
        if m.len() != 9 || nbt > 256 || nct > 16 || g[3].len() != words + nct {
            return Err(bad("a flystick needs [id qu nbt nct][x y z][9 matrix values][buttons controllers]"));
        }
        let rotation = DMat3::from_cols_array(&[m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]]);
        let pose = (*q > 0.0).then(|| Pose { position: DVec3::new(*x, *y, *z) * 1e-3, rotation });
        let buttons = g[3].first().map_or(0, |&b| b.clamp(0.0, u32::MAX as f64) as u32);
        let c = |k: usize| if k < nct { g[3][words + k].clamp(-1.0, 1.0) } else { 0.0 };
        out.push(Flystick { id: *id as u32, pose, buttons, joystick: [c(0), c(1)] });
    }
    Ok(out)
}

/// Flystick `id` in a datagram; malformed `6df2` lines are logged and skipped.
pub fn flystick_in_datagram(text: &str, id: u32) -> Option<Flystick> {
    let mut found = None;
    for line in text.lines().filter(|l| l.split_whitespace().next() == Some("6df2")) {
        match parse_6df2(line) {
            Ok(f) => found = f.into_iter().find(|f| f.id == id).or(found),
            Err(e) => tracing::warn!("tracker: skipping {e}"),
        }
    }
    found
}

/// Listens for DTrack datagrams; the newest pose of `body` is kept for the display loop.
pub struct UdpTracker {
    pub latest: Arc<Mutex<Option<Pose>>>,
    /// The newest state of each Flystick id seen (the first 16).
    pub flysticks: Arc<Mutex<Vec<Flystick>>>,
    pub port: u16,
}

impl UdpTracker {
    pub fn bind(addr: &str, body: u32) -> std::io::Result<Self> {
        let sock = UdpSocket::bind(addr)?;
        sock.set_read_timeout(Some(Duration::from_millis(200)))?;
        let port = sock.local_addr()?.port();
        let latest = Arc::new(Mutex::new(None));
        let flysticks = Arc::new(Mutex::new(Vec::<Flystick>::new()));
        let out = Arc::downgrade(&latest);
        let sticks = flysticks.clone();
        std::thread::Builder::new().name("dtrack".into()).spawn(move || {
            let mut buf = [0u8; 8192];
            // Ends when the tracker handle is dropped.
            while let Some(slot) = out.upgrade() {
                if let Ok(n) = sock.recv(&mut buf) {
                    let Ok(text) = std::str::from_utf8(&buf[..n]) else { continue };
                    if let Some(p) = body_in_datagram(text, body) {
                        if let Ok(mut l) = slot.lock() {
                            *l = Some(p);
                        }
                    }
                    let seen: Vec<Flystick> = text.lines().filter_map(|l| parse_6df2(l).ok()).flatten().collect();
                    if let (false, Ok(mut all)) = (seen.is_empty(), sticks.lock()) {
                        for f in seen {
                            if let Some(i) = all.iter().position(|g| g.id == f.id) {
                                all[i] = f;
                            } else if all.len() < 16 {
                                all.push(f);
                            }
                        }
                    }
                }
            }
        })?;
        Ok(Self { latest, flysticks, port })
    }

    pub fn pose(&self) -> Option<Pose> {
        self.latest.lock().ok().and_then(|p| *p)
    }

    pub fn flystick(&self, id: u32) -> Option<Flystick> {
        self.flysticks.lock().ok().and_then(|f| f.iter().find(|f| f.id == id).copied())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINE: &str =
        "6d 2 [0 1.000][100.0 1600.0 1500.0 0 0 0][1 0 0 0 1 0 0 0 1] [3 0.000][0 0 0 0 0 0][1 0 0 0 1 0 0 0 1]";

    #[test]
    fn parses_bodies_in_metres() {
        let b = parse_6d(LINE).unwrap();
        assert_eq!(b.len(), 2);
        assert_eq!(b[0].0, 0);
        assert!((b[0].2.position - DVec3::new(0.1, 1.6, 1.5)).length() < 1e-12);
        assert_eq!(b[0].2.rotation, DMat3::IDENTITY);
        // Body 3 is untracked (quality 0): not reported as a pose.
        assert!(body_in_datagram(&format!("fr 7\n{LINE}\n"), 3).is_none());
        assert!(body_in_datagram(&format!("fr 7\n{LINE}\n"), 0).is_some());
    }

    #[test]
    fn malformed_lines_are_errors_and_skipped() {
        for bad in [
            "6d",
            "6d x [0 1][0 0 0 0 0 0][1 0 0 0 1 0 0 0 1]",
            "6d 1 [0 1][0 0 0][1 0 0 0 1 0 0 0 1]",
            "6d 1 [0 1][0 0 0 0 0 0][1 0 0 0 1 0 0 0]",
            "6d 2 [0 1][0 0 0 0 0 0][1 0 0 0 1 0 0 0 1]",
            "6d 1 [0 1][0 0 nan 0 0 0][1 0 0 0 1 0 0 0 1]",
            "6d 1 [0 1][0 0 abc 0 0 0][1 0 0 0 1 0 0 0 1]",
        ] {
            assert!(matches!(parse_6d(bad), Err(DtrackError::Malformed(_))), "{bad}");
        }
        assert_eq!(parse_6d("3d 1 [0 1][0 0 0]"), Err(DtrackError::NotSixD));
        // A Flystick line is not a body line (nor malformed as one).
        assert_eq!(parse_6d("6df2 1 1 [0 1 6 2][0 0 0][1 0 0 0 1 0 0 0 1][0 0 0]"), Err(DtrackError::NotSixD));
        // A datagram with one bad and one good 6d line yields the good one.
        let text = format!("6d 1 [0 1][garbage]\n{LINE}");
        assert!(body_in_datagram(&text, 0).is_some());
    }

    #[test]
    fn flystick_lines_give_pose_buttons_and_joystick() {
        let line = "6df2 1 1 [0 1.000 6 2][100 1200 -300][1 0 0 0 1 0 0 0 1][5 0.25 -1.5]";
        let f = parse_6df2(line).unwrap();
        assert_eq!(f.len(), 1);
        assert!((f[0].pose.unwrap().position - DVec3::new(0.1, 1.2, -0.3)).length() < 1e-12);
        assert!(f[0].pressed(0) && !f[0].pressed(1) && f[0].pressed(2));
        assert_eq!(f[0].joystick, [0.25, -1.0], "controllers clamp to [-1, 1]");
        // Untracked: buttons still count.
        let f = parse_6df2("6df2 1 1 [0 0.000 6 2][0 0 0][0 0 0 0 0 0 0 0 0][2 0 0]").unwrap();
        assert!(f[0].pose.is_none() && f[0].pressed(1));
        for bad in [
            "6df2 1 1 [0 1 6 2][0 0 0][1 0 0 0 1 0 0 0 1][1 0]",
            "6df2 1 1 [0 1 6 2][0 0][1 0 0 0 1 0 0 0 1][1 0 0]",
            "6df2 1 2 [0 1 6 2][0 0 0][1 0 0 0 1 0 0 0 1][1 0 0]",
            "6df2 1 1 [0 1 6 2][0 0 nan][1 0 0 0 1 0 0 0 1][1 0 0]",
            "6df2 x",
        ] {
            assert!(matches!(parse_6df2(bad), Err(DtrackError::Malformed(_))), "{bad}");
        }
        let text = format!("6d 0\n6df2 1 1 [garbage]\n{line}\n");
        assert_eq!(flystick_in_datagram(&text, 0).map(|f| f.buttons), Some(5));
        assert!(flystick_in_datagram(&text, 1).is_none());
    }

    #[test]
    fn a_udp_stream_on_loopback_updates_the_pose() {
        let t = UdpTracker::bind("127.0.0.1:0", 0).unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let to = ("127.0.0.1", t.port);
        tx.send_to(b"6d 1 [0 1][not numbers][1 0 0 0 1 0 0 0 1]", to).unwrap();
        for i in 0..20 {
            let d = format!("fr {i}\n6d 1 [0 1.0][{} 1700 2000 0 0 0][1 0 0 0 1 0 0 0 1]\n", i * 10);
            tx.send_to(d.as_bytes(), to).unwrap();
            std::thread::sleep(Duration::from_millis(5));
        }
        let start = std::time::Instant::now();
        while t.pose().is_none_or(|p| (p.position.x - 0.19).abs() > 1e-9) {
            if start.elapsed() > Duration::from_secs(5) {
                panic!("timed out: the last pose never arrived: {:?}", t.pose());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!((t.pose().unwrap().position - DVec3::new(0.19, 1.7, 2.0)).length() < 1e-9);
    }
}
