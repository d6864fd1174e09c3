//! voxwarp's network layer: the 2.5D frame protocol, the render server, the client, the codecs
//! and an in-process link simulator.
//!
//! Data flows one way: frame source → [`codec`] → [`wire`] → [`client`] → [`slot::FrameSlot`],
//! which the display reads without ever waiting.
//!
//! # Wire format (version [`wire::VERSION`])
//!
//! TCP, little-endian. Every message is
//!
//! ```text
//! u32 length   bytes that follow (1 + header + blobs), at most wire::MAX_MESSAGE
//! u8  kind     1 Hello, 2 Welcome, 3 SelectScene, 4 SetTransferFunction, 5 RenderRequest,
//!              6 FramePair, 7 Error, 8 Bye, 9 Status, 10 StatusReply,
//!              11 Assign, 12 Queued, 13 Assigned, 14 Lost (these four: the manager),
//!              15 Ack (rate control: acks usually ride on RenderRequest.acked)
//! u32 hlen     length of the JSON header
//! [hlen]       the header: the serde JSON of the message's struct in [`wire`]
//! [..]         binary blobs the header describes (FramePair only: per eye, color then depth,
//!              with the lengths and codecs in the header)
//! ```
//!
//! A session: the client sends `Hello {version, token}`; the server answers `Welcome` with the
//! scenes it offers and how it renders them (its `Look`: step, interpolation, shading and
//! gradient, pre-integration, so a viewer's own ground truth can match; a look out of bounds
//! ends the session), or `Error` and closes when the version or token is wrong. Then the client
//! sends `SelectScene`, `SetTransferFunction` and `RenderRequest`s (a timestamp and both eyes'
//! view, projection and viewport); the server answers each render request it gets to (it merges
//! those that queue up, keeping the newest) with one `FramePair` for that timestamp. `Bye` ends
//! the session from either side. Anything malformed — a wrong first message, an oversize length,
//! a bad header, an unknown kind — closes that connection alone, with the reason logged.
//!
//! A `Status` in place of Hello gets one `StatusReply` (what the server's mDNS announcement says,
//! and how many clients it has) and the connection closes.
//!
//! # The resource manager ([`manager`])
//!
//! A client sends `Assign {volume, backend}`. The manager answers `Queued {position}` as often
//! as its place changes, then `Assigned {addr}`: the client opens a session with that server
//! and keeps the manager connection open while it lasts. Closing it (or `Bye`) frees the
//! server. `Lost` tells the client its server went away; it may send `Assign` again.

pub mod client;
pub mod codec;
pub mod crop;
pub mod discovery;
pub mod link;
pub mod manager;
pub mod rate;
pub mod server;
pub mod slot;
pub mod tls;
pub mod wire;
