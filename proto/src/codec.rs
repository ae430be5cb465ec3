//! The wire codec: one format-version byte, then the message as MessagePack with named
//! fields; JSON for diagnostics.
//!
//! Why MessagePack with named fields: it is compact and fast (a leader command encodes
//! in well under a microsecond and takes about 300 bytes), it has a mature decoder in
//! every language a hospital's tooling is likely to use (`msgpack.unpackb(buf[1:])` in
//! Python gives a dict with the same field names as these types), and because it is
//! self-describing a decoding error can name the field that failed. Positional formats
//! (bincode, postcard) are smaller but Rust-centric and can only report byte offsets.
//!
//! Untrusted bytes: the whole input is bounded by the message type's
//! [`WireMessage::MAX_ENCODED_BYTES`] before decoding starts, strings and sequences are
//! read from that bounded input (rmp-serde's reader copies at most what is present, so a
//! forged length cannot make it allocate more), nesting depth is limited, and trailing
//! bytes are an error. Decoding never panics; the fuzz target in `fuzz/` checks that.

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::messages::*;

/// The first byte of every encoded message. Bump it with any change to a message's
/// fields or their meaning.
pub const FORMAT_VERSION: u8 = 2;

/// Nesting limit for decoding; our deepest message nests five levels.
const MAX_DEPTH: usize = 16;

/// A message type that crosses the network.
pub trait WireMessage: Serialize + DeserializeOwned {
    /// The message's name in errors and logs.
    const NAME: &'static str;
    /// Encoded size limit in bytes, format byte included; larger input is refused
    /// before decoding.
    const MAX_ENCODED_BYTES: usize;
}

macro_rules! wire_message {
    ($($ty:ty => $max:expr),* $(,)?) => {
        $(impl WireMessage for $ty {
            const NAME: &'static str = stringify!($ty);
            const MAX_ENCODED_BYTES: usize = $max;
        })*
    };
}

wire_message! {
    LeaderCommand => 1024,
    EngageRequest => 1024,
    EngageReply => 2048,
    FollowerState => 4096,
    HapticFeedback => 512,
    FieldRef => 512,
    FieldManifest => 64 * 1024,
    FieldAnnouncement => 1024,
}

/// Why a message could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("{message}: empty input")]
    Empty { message: &'static str },
    #[error("{message}: {len} bytes exceeds the limit of {max}")]
    TooLarge { message: &'static str, len: usize, max: usize },
    #[error("{message}: format version {found} is not supported (expected {expected})")]
    UnsupportedVersion { message: &'static str, found: u8, expected: u8 },
    #[error("{message}: field `{field}`: {detail}")]
    Malformed { message: &'static str, field: String, detail: String },
    #[error("{message}: {count} trailing bytes after the message")]
    TrailingBytes { message: &'static str, count: usize },
}

/// Why a message could not be encoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("{message}: encoded size {len} exceeds the limit of {max} bytes")]
    TooLarge { message: &'static str, len: usize, max: usize },
    #[error("{message}: {detail}")]
    Serialize { message: &'static str, detail: String },
}

/// Encodes `message` into a new buffer.
pub fn encode<M: WireMessage>(message: &M) -> Result<Vec<u8>, EncodeError> {
    let mut buf = Vec::with_capacity(256);
    encode_into(message, &mut buf)?;
    Ok(buf)
}

/// Encodes `message` into `buf`, replacing its contents and reusing its capacity (so a
/// publisher at 1 kHz allocates only while its buffer grows).
pub fn encode_into<M: WireMessage>(message: &M, buf: &mut Vec<u8>) -> Result<(), EncodeError> {
    buf.clear();
    buf.push(FORMAT_VERSION);
    rmp_serde::encode::write_named(buf, message)
        .map_err(|e| EncodeError::Serialize { message: M::NAME, detail: e.to_string() })?;
    if buf.len() > M::MAX_ENCODED_BYTES {
        let len = buf.len();
        buf.clear();
        return Err(EncodeError::TooLarge { message: M::NAME, len, max: M::MAX_ENCODED_BYTES });
    }
    Ok(())
}

/// Decodes one message from untrusted bytes. Decoding checks structure only; call
/// [`crate::Validate::validate`] before acting on the result.
pub fn decode<M: WireMessage>(bytes: &[u8]) -> Result<M, DecodeError> {
    let message = M::NAME;
    let (&version, body) = bytes.split_first().ok_or(DecodeError::Empty { message })?;
    if bytes.len() > M::MAX_ENCODED_BYTES {
        return Err(DecodeError::TooLarge { message, len: bytes.len(), max: M::MAX_ENCODED_BYTES });
    }
    if version != FORMAT_VERSION {
        return Err(DecodeError::UnsupportedVersion { message, found: version, expected: FORMAT_VERSION });
    }
    let mut rest = body;
    let decoded = {
        let mut de = rmp_serde::Deserializer::new(&mut rest);
        de.set_max_depth(MAX_DEPTH);
        serde_path_to_error::deserialize::<_, M>(&mut de)
    };
    let decoded = decoded.map_err(|e| DecodeError::Malformed {
        message,
        field: field_path(e.path()),
        detail: e.into_inner().to_string(),
    })?;
    if !rest.is_empty() {
        return Err(DecodeError::TrailingBytes { message, count: rest.len() });
    }
    Ok(decoded)
}

/// The message as pretty JSON, for logs, diagnostics and tools.
pub fn to_json<M: WireMessage>(message: &M) -> String {
    // Serialising these plain types to JSON cannot fail: every map key is a string and
    // non-finite floats become `null`.
    serde_json::to_string_pretty(message).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
}

/// Parses the JSON written by [`to_json`] (or by hand), naming the field that failed.
pub fn from_json<M: WireMessage>(json: &str) -> Result<M, DecodeError> {
    let mut de = serde_json::Deserializer::from_str(json);
    let decoded = serde_path_to_error::deserialize::<_, M>(&mut de).map_err(|e| DecodeError::Malformed {
        message: M::NAME,
        field: field_path(e.path()),
        detail: e.into_inner().to_string(),
    })?;
    de.end().map_err(|e| DecodeError::Malformed { message: M::NAME, field: ".".into(), detail: e.to_string() })?;
    Ok(decoded)
}

fn field_path(path: &serde_path_to_error::Path) -> String {
    let text = path.to_string();
    if text.is_empty() || text == "?" {
        ".".to_owned()
    } else {
        text
    }
}

/// One received payload as a JSON line for diagnostic tools: `{"message": ..}` when it
/// decodes and validates, `{"error": ".."}` naming what was wrong otherwise.
pub fn describe<M: WireMessage + crate::Validate>(bytes: &[u8], ctx: &crate::ValidationContext) -> serde_json::Value {
    let checked =
        decode::<M>(bytes).map_err(|e| e.to_string()).and_then(|m| m.validate(ctx).map_err(|e| e.to_string()));
    match checked.and_then(|m| serde_json::to_value(&m).map_err(|e| e.to_string())) {
        Ok(value) => serde_json::json!({ "type": M::NAME, "message": value }),
        Err(error) => serde_json::json!({ "type": M::NAME, "error": error }),
    }
}
