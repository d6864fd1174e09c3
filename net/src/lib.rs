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
//!              6 FramePair, 7 Error, 8 Bye
//! u32 hlen     length of the JSON header
//! [hlen]       the header: the serde JSON of the message's struct in [`wire`]
//! [..]         binary blobs the header describes (FramePair only: per eye, color then depth,
//!              with the lengths and codecs in the header)
//! ```
//!
//! A session: the client sends `Hello {version, token}`; the server answers `Welcome` with the
//! scenes it offers, or `Error` and closes when the version or token is wrong. Then the client
//! sends `SelectScene`, `SetTransferFunction` and `RenderRequest`s (a timestamp and both eyes'
//! view, projection and viewport); the server answers each render request it gets to (it merges
//! those that queue up, keeping the newest) with one `FramePair` for that timestamp. `Bye` ends
//! the session from either side. Anything malformed — a wrong first message, an oversize length,
//! a bad header, an unknown kind — closes that connection alone, with the reason logged.

pub mod client;
pub mod codec;
pub mod link;
pub mod server;
pub mod slot;
pub mod wire;
