//! Messages and their framing. See the crate docs for the byte layout.

use glam::DMat4;
use reprojection::{DepthHeuristic, DepthPrecision, DepthRange, Eye, Look, Viewport};
use serde::{Deserialize, Serialize};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

pub const VERSION: u32 = 1;
/// No message may be longer: a Full-HD stereo pair is ~20 MB raw, so this leaves room while
/// bounding what a peer can make us allocate.
pub const MAX_MESSAGE: usize = 64 << 20;
const MAX_HEADER: usize = 1 << 20;
/// The first message (Hello or Status) is read before the token is checked: a few KiB at most,
/// so a flood of unauthenticated connections costs little memory.
pub const MAX_HELLO: usize = 4 << 10;
/// A client's messages after the handshake: requests, scene and transfer-function changes.
/// Inline transfer functions are the largest.
pub const MAX_CLIENT_MESSAGE: usize = 64 << 10;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[repr(u8)]
pub enum Kind {
    Hello = 1,
    Welcome = 2,
    SelectScene = 3,
    SetTransferFunction = 4,
    RenderRequest = 5,
    FramePair = 6,
    Error = 7,
    Bye = 8,
    /// Before Hello, instead of it: what the server offers and how busy it is.
    Status = 9,
    StatusReply = 10,
    /// Client → manager: a server, please.
    Assign = 11,
    /// Manager → client: none free yet; you wait at this place.
    Queued = 12,
    /// Manager → client: this server is yours while this connection stays open.
    Assigned = 13,
    /// Manager → client: your server went away; send Assign again for another.
    Lost = 14,
    /// Client → server: this frame pair arrived (rate control, [`crate::rate`]).
    Ack = 15,
}

impl Kind {
    fn from_u8(b: u8) -> Option<Self> {
        use Kind::*;
        [
            Hello,
            Welcome,
            SelectScene,
            SetTransferFunction,
            RenderRequest,
            FramePair,
            Error,
            Bye,
            Status,
            StatusReply,
            Assign,
            Queued,
            Assigned,
            Lost,
            Ack,
        ]
        .into_iter()
        .find(|k| *k as u8 == b)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub version: u32,
    pub client: String,
    #[serde(default)]
    pub token: Option<String>,
    /// The client acknowledges each frame pair; without acks the server cannot tell what the
    /// link delivers and renders whatever is asked.
    #[serde(default)]
    pub acks: bool,
}

/// Pairs arrived at the client (their timestamps, at most [`MAX_ACKS`]), sent alone only when
/// no request has carried them for a while ([`RenderRequest::acked`] usually does).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ack {
    pub acked: Vec<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    pub version: u32,
    pub server: String,
    pub scenes: Vec<String>,
    /// How the server renders its frames, so a viewer can render a ground truth that matches
    /// them; absent from a server that does not say.
    #[serde(default)]
    pub look: Option<Look>,
}

/// A server's answer to [`Kind::Status`]. It says no more than its mDNS announcement, so it is
/// answered before the token is checked; the manager polls it, which doubles as a health check.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ServerStatus {
    pub server: String,
    /// `cpu`, `gpu` or `mpi`.
    pub backend: String,
    pub volumes: Vec<String>,
    /// Sessions past the handshake now.
    pub clients: u32,
    pub max_clients: u32,
    pub token: bool,
    pub tls: bool,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct AssignRequest {
    pub client: String,
    /// A volume the server must offer; any server when absent.
    #[serde(default)]
    pub volume: Option<String>,
    /// `cpu`, `gpu` or `mpi`; any when absent.
    #[serde(default)]
    pub backend: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Queued {
    /// 1 = next.
    pub position: u32,
    pub reason: String,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Assigned {
    pub server: String,
    pub addr: std::net::SocketAddr,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Lost {
    pub server: String,
    pub reason: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelectScene {
    pub scene: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SetTransferFunction {
    /// A preset name or inline JSON control points, as `--tf` takes them (files are not opened).
    pub tf: String,
}

/// One eye of a render request.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EyeView {
    pub eye: Eye,
    pub view: DMat4,
    pub proj: DMat4,
    pub viewport: Viewport,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RenderRequest {
    /// When the pose was sampled, client clock, ns. Both eyes of the reply carry it.
    pub timestamp_ns: u64,
    /// The display's request id, echoed in the reply: two servers of one display get the same
    /// ids, so their frames are matched by it (thesis 6.4). 0 from clients that do not number.
    #[serde(default)]
    pub request: u64,
    pub eyes: Vec<EyeView>,
    pub heuristic: DepthHeuristic,
    /// Lit color, or unlit color and normals for the display to light (deferred shading).
    #[serde(default)]
    pub lighting: reprojection::Lighting,
    /// Rate control ([`crate::rate`]): timestamps of the pairs that arrived since the last
    /// request, at most [`MAX_ACKS`]. Acks ride on requests, which go out every vsync anyway,
    /// so they add no messages to the uplink.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub acked: Vec<u64>,
    /// The time step to render, for a time-varying volume (taken modulo its step count); both
    /// eyes of the reply show it. `None`: step 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<u64>,
}

/// Acks one request may carry.
pub const MAX_ACKS: usize = 64;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ColorCodec {
    Raw,
    Snappy,
    /// Lossy: JPEG (quality 1..=100) of the premultiplied RGB, the alpha plane lossless
    /// beside it ([`crate::codec`]).
    Jpeg(u8),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DepthCodec {
    Raw,
    Snappy,
    /// voxwarp's depth codec: MED prediction, then snap (see [`crate::codec`]).
    PredictSnappy,
}

/// Header of one eye in a frame pair; its blobs follow in order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EyeFrameHeader {
    pub eye: Eye,
    pub width: u32,
    pub height: u32,
    pub depth_range: DepthRange,
    pub precision: DepthPrecision,
    pub view: DMat4,
    pub proj: DMat4,
    pub viewport: Viewport,
    pub color_codec: ColorCodec,
    pub color_len: u32,
    pub depth_codec: DepthCodec,
    pub depth_len: u32,
    /// Deferred shading: the normal blob's length (after the depth blob; 0 = lit color) and
    /// the model the display lights with.
    #[serde(default)]
    pub normal_len: u32,
    #[serde(default)]
    pub shading: Option<reprojection::Shading>,
    /// Only this rectangle's pixels are in the blobs; the rest of the frame is empty (holes,
    /// transparent black). `None`: the whole frame.
    #[serde(default)]
    pub crop: Option<crate::crop::Rect>,
    /// A multi-layer frame's layers, whose blobs follow the normals in order (color, front
    /// depth, back depth each), through the same codecs and crop. Absent for one layer.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub layers: Vec<LayerBlobs>,
    /// What the server chose for this frame (`--layers auto`, `--depth-bits auto`), and why.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub why: Option<reprojection::FrameChoices>,
    pub render_ms: f64,
    pub compress_ms: f64,
}

/// The blob lengths of one layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LayerBlobs {
    pub color_len: u32,
    pub front_len: u32,
    pub back_len: u32,
}

impl LayerBlobs {
    pub fn len(&self) -> usize {
        self.color_len as usize + self.front_len as usize + self.back_len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FramePairHeader {
    pub timestamp_ns: u64,
    /// The id of the request this pair answers.
    #[serde(default)]
    pub request: u64,
    /// Render requests merged away (superseded) since the previous reply.
    pub merged: u64,
    pub eyes: Vec<EyeFrameHeader>,
    /// The time step both eyes show; absent for a static volume.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<u32>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorMsg {
    pub message: String,
    /// What kind of refusal, for a client to act on (and explain) without reading the text.
    #[serde(default)]
    pub code: ErrorCode,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ErrorCode {
    #[default]
    Other,
    Handshake,
    Version,
    Token,
    Full,
    /// The server's renderer failed for good (an MPI rank lost), or could not open the scene.
    Renderer,
}

impl ErrorMsg {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self { message: message.into(), code }
    }
}

/// A decoded message: kind, JSON header and blobs.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    pub kind: Kind,
    pub header: Vec<u8>,
    pub blobs: Vec<u8>,
}

#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("connection: {0}")]
    Io(#[from] std::io::Error),
    #[error("message of {len} bytes exceeds the limit of {max}")]
    TooLarge { len: usize, max: usize },
    #[error("message of {0} bytes is too short")]
    TooShort(usize),
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    #[error("header of {0} bytes does not fit the message or the limit")]
    BadHeaderLength(usize),
    #[error("bad {kind:?} header: {msg}")]
    BadHeader { kind: Kind, msg: String },
    #[error("expected {expected:?}, got {got:?}")]
    Unexpected { expected: Kind, got: Kind },
    #[error("peer closed the connection")]
    Closed,
    #[error("nothing received for {0:?}")]
    Idle(std::time::Duration),
    #[error("a message of {len} bytes stalled: not all of it within {timeout:?}")]
    Stalled { len: usize, timeout: std::time::Duration },
}

impl Message {
    pub fn new<T: Serialize>(kind: Kind, header: &T, blobs: Vec<u8>) -> Self {
        Self { kind, header: serde_json::to_vec(header).expect("wire headers serialize"), blobs }
    }

    pub fn decode<T: for<'de> Deserialize<'de>>(&self) -> Result<T, WireError> {
        serde_json::from_slice(&self.header).map_err(|e| WireError::BadHeader { kind: self.kind, msg: e.to_string() })
    }

    pub fn expect<T: for<'de> Deserialize<'de>>(&self, kind: Kind) -> Result<T, WireError> {
        if self.kind != kind {
            return Err(WireError::Unexpected { expected: kind, got: self.kind });
        }
        self.decode()
    }

    /// The framed bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let len = 1 + 4 + self.header.len() + self.blobs.len();
        let mut out = Vec::with_capacity(4 + len);
        out.extend_from_slice(&(len as u32).to_le_bytes());
        out.push(self.kind as u8);
        out.extend_from_slice(&(self.header.len() as u32).to_le_bytes());
        out.extend_from_slice(&self.header);
        out.extend_from_slice(&self.blobs);
        out
    }
}

pub async fn write_message<W: AsyncWrite + Unpin>(w: &mut W, m: &Message) -> Result<(), WireError> {
    let bytes = m.to_bytes();
    if bytes.len() - 4 > MAX_MESSAGE {
        return Err(WireError::TooLarge { len: bytes.len() - 4, max: MAX_MESSAGE });
    }
    w.write_all(&bytes).await?;
    w.flush().await?;
    Ok(())
}

/// Reads one message; the length is checked before anything is allocated.
pub async fn read_message<R: AsyncRead + Unpin>(r: &mut R) -> Result<Message, WireError> {
    read_message_limited(r, MAX_MESSAGE).await
}

/// [`read_message`] with a tighter cap, for peers that have no business sending much.
pub async fn read_message_limited<R: AsyncRead + Unpin>(r: &mut R, max: usize) -> Result<Message, WireError> {
    let len = read_length(r, max).await?;
    let mut body = vec![0u8; len];
    r.read_exact(&mut body).await?;
    parse_body(body)
}

/// [`read_message_limited`] that waits at most `idle` for a message to begin, and `body` for
/// the rest of it once it has: a peer that stalls mid-message does not pin its buffer.
pub async fn read_message_timed<R: AsyncRead + Unpin>(
    r: &mut R,
    max: usize,
    idle: std::time::Duration,
    body: std::time::Duration,
) -> Result<Message, WireError> {
    let len = tokio::time::timeout(idle, read_length(r, max)).await.map_err(|_| WireError::Idle(idle))??;
    let mut buf = vec![0u8; len];
    tokio::time::timeout(body, r.read_exact(&mut buf))
        .await
        .map_err(|_| WireError::Stalled { len, timeout: body })??;
    parse_body(buf)
}

async fn read_length<R: AsyncRead + Unpin>(r: &mut R, max: usize) -> Result<usize, WireError> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len).await {
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Err(WireError::Closed),
        Err(e) => return Err(e.into()),
    }
    let len = u32::from_le_bytes(len) as usize;
    if len > max.min(MAX_MESSAGE) {
        return Err(WireError::TooLarge { len, max: max.min(MAX_MESSAGE) });
    }
    if len < 5 {
        return Err(WireError::TooShort(len));
    }
    Ok(len)
}

fn parse_body(mut body: Vec<u8>) -> Result<Message, WireError> {
    let len = body.len();
    let kind = Kind::from_u8(body[0]).ok_or(WireError::UnknownKind(body[0]))?;
    let hlen = u32::from_le_bytes([body[1], body[2], body[3], body[4]]) as usize;
    if hlen > MAX_HEADER || 5 + hlen > len {
        return Err(WireError::BadHeaderLength(hlen));
    }
    let blobs = body.split_off(5 + hlen);
    let header = body[5..].to_vec();
    Ok(Message { kind, header, blobs })
}
