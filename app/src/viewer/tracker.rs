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

/// Bodies of one `6d` line: (id, quality, pose).
pub fn parse_6d(line: &str) -> Result<Vec<(u32, f64, Pose)>, DtrackError> {
    let rest = line.trim().strip_prefix("6d").ok_or(DtrackError::NotSixD)?;
    let bad = |m: &str| DtrackError::Malformed(format!("{m} in '{}'", line.trim()));
    let mut parts = rest.trim_start().splitn(2, char::is_whitespace);
    let n: usize = parts.next().and_then(|s| s.parse().ok()).ok_or_else(|| bad("no body count"))?;
    if n > 64 {
        return Err(bad("more than 64 bodies"));
    }
    let groups: Vec<Vec<f64>> = parts
        .next()
        .unwrap_or("")
        .split('[')
        .skip(1)
        .map(|g| g.trim_end().trim_end_matches(']').split_whitespace().map(str::parse).collect::<Result<Vec<f64>, _>>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad("a number that does not parse"))?;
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
    for line in text.lines().filter(|l| l.trim_start().starts_with("6d")) {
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

/// Listens for DTrack datagrams; the newest pose of `body` is kept for the display loop.
pub struct UdpTracker {
    pub latest: Arc<Mutex<Option<Pose>>>,
    pub port: u16,
}

impl UdpTracker {
    pub fn bind(addr: &str, body: u32) -> std::io::Result<Self> {
        let sock = UdpSocket::bind(addr)?;
        sock.set_read_timeout(Some(Duration::from_millis(200)))?;
        let port = sock.local_addr()?.port();
        let latest = Arc::new(Mutex::new(None));
        let out = Arc::downgrade(&latest);
        std::thread::Builder::new().name("dtrack".into()).spawn(move || {
            let mut buf = [0u8; 8192];
            // Ends when the tracker handle is dropped.
            while let Some(slot) = out.upgrade() {
                if let Ok(n) = sock.recv(&mut buf) {
                    if let Some(p) = std::str::from_utf8(&buf[..n]).ok().and_then(|t| body_in_datagram(t, body)) {
                        if let Ok(mut l) = slot.lock() {
                            *l = Some(p);
                        }
                    }
                }
            }
        })?;
        Ok(Self { latest, port })
    }

    pub fn pose(&self) -> Option<Pose> {
        self.latest.lock().ok().and_then(|p| *p)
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
        // A datagram with one bad and one good 6d line yields the good one.
        let text = format!("6d 1 [0 1][garbage]\n{LINE}");
        assert!(body_in_datagram(&text, 0).is_some());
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
