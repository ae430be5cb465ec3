//! What the two sites' Foxglove views share: the follower's and the leader's sessions
//! each log to one `foxglove::Context` (the Foxglove SDK, crate `foxglove` 0.30, whose
//! MCAP writer and WebSocket server are its sinks). Here: wire poses as Foxglove's own
//! `foxglove.PoseInFrame`; the JSON channels of our own `telefield.*` records (their
//! schema is ours, so written here, as an object schema: the fields are the serde types
//! in `proto` and the sites' recorders); the live server, read only, each latched
//! topic's last message handed to every new subscriber; and the stdout line that says
//! where the server listens.

use std::io::Write;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use foxglove::schemas::{Pose, PoseInFrame, Quaternion, Timestamp, Vector3};
use foxglove::{Context, PartialMetadata, RawChannel, Schema};

/// The JSON schema of every `telefield.*` record: an object.
const OBJECT_SCHEMA: &str = r#"{"type":"object"}"#;

/// A Foxglove timestamp from nanoseconds of the wall clock.
pub fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

/// A wire pose as Foxglove's.
pub fn pose(p: &proto::geometry::Pose) -> Pose {
    let (t, q) = (&p.position, &p.orientation);
    Pose {
        position: Some(Vector3 { x: t.x, y: t.y, z: t.z }),
        orientation: Some(Quaternion { x: q.x, y: q.y, z: q.z, w: q.w }),
    }
}

/// A flange pose in `base`, at `ns`.
pub fn pose_in_base(ns: u64, p: &proto::geometry::Pose) -> PoseInFrame {
    PoseInFrame { timestamp: Some(timestamp(ns)), frame_id: "base".into(), pose: Some(pose(p)) }
}

/// A channel of one of our JSON records (`schema`, e.g. `telefield.FollowerState`) on
/// `topic`.
pub fn json_channel(
    context: &Arc<Context>,
    topic: &str,
    schema: &str,
) -> Result<Arc<RawChannel>, foxglove::FoxgloveError> {
    context
        .channel_builder(topic)
        .message_encoding("json")
        .schema(Schema::new(schema, "jsonschema", OBJECT_SCHEMA.as_bytes()))
        .build_raw()
}

/// Logs `value` as JSON on `channel` at `log_time` (nanoseconds).
pub fn log_json(channel: &RawChannel, log_time: u64, value: &impl serde::Serialize) -> Result<(), serde_json::Error> {
    channel.log_with_meta(&serde_json::to_vec(value)?, PartialMetadata::with_log_time(log_time));
    Ok(())
}

/// The last message of a topic that is shown once (the airway, once per field version),
/// given again to each live client as it subscribes: a viewer who joins later sees it
/// too, and the recording holds it once.
pub struct Latched {
    channel: Arc<RawChannel>,
    last: Mutex<Option<(Vec<u8>, u64)>>,
}

impl Latched {
    pub fn new(channel: Arc<RawChannel>) -> Arc<Self> {
        Arc::new(Self { channel, last: Mutex::new(None) })
    }

    /// Logs `message` at `ns` to every sink and keeps it for later subscribers.
    pub fn log(&self, message: &impl foxglove::Encode, ns: u64) {
        let mut bytes = Vec::with_capacity(message.encoded_len().unwrap_or(1024));
        if let Err(e) = message.encode(&mut bytes) {
            tracing::warn!(topic = self.channel.topic(), error = %e, "cannot encode the message");
            return;
        }
        self.channel.log_with_meta(&bytes, PartialMetadata::with_log_time(ns));
        *self.last.lock().unwrap_or_else(|e| e.into_inner()) = Some((bytes, ns));
    }
}

/// Hands each subscriber of a latched topic its last message.
struct LatchListener(Vec<Arc<Latched>>);

impl foxglove::websocket::ServerListener for LatchListener {
    fn on_subscribe(&self, client: foxglove::websocket::Client, channel: foxglove::websocket::ChannelView) {
        for latched in self.0.iter().filter(|l| l.channel.id() == channel.id()) {
            if let Some((bytes, ns)) = &*latched.last.lock().unwrap_or_else(|e| e.into_inner()) {
                let meta = PartialMetadata::with_log_time(*ns);
                latched.channel.log_with_meta_to_sink(bytes, meta, client.sink_id());
            }
        }
    }
}

/// Why the live view could not start.
#[derive(Debug, thiserror::Error)]
#[error("the live view on {address}: {source}")]
pub struct LiveViewError {
    pub address: SocketAddr,
    #[source]
    pub source: foxglove::FoxgloveError,
}

/// Serves `context`'s channels live over `foxglove.websocket.v1` on `address` (port 0:
/// one the system gives), read only (no capabilities are advertised, so no client
/// publishes, calls services or sets parameters), each `latched` topic's last message
/// given to each new subscriber; the address it listens on.
pub fn serve_live(
    context: &Arc<Context>,
    address: SocketAddr,
    name: &str,
    latched: Vec<Arc<Latched>>,
) -> Result<(foxglove::WebSocketServerHandle, SocketAddr), LiveViewError> {
    let handle = context
        .websocket_server()
        .name(name)
        .listener(Arc::new(LatchListener(latched)))
        .bind(address.ip().to_string(), address.port())
        .start_blocking()
        .map_err(|source| LiveViewError { address, source })?;
    let bound = SocketAddr::new(address.ip(), handle.port());
    Ok((handle, bound))
}

/// Says where the live view listens: logged, and one stdout line
/// `{"live_view":"ws://ADDRESS"}` for whoever started the site (with port 0 it is the
/// only way to know).
pub fn announce(address: SocketAddr) {
    tracing::info!(%address, "live view (the Foxglove WebSocket protocol, read only)");
    println!("{}", serde_json::json!({ "live_view": format!("ws://{address}") }));
    let _ = std::io::stdout().flush();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_timestamp_splits_seconds_and_nanoseconds() {
        let t = timestamp(3_000_000_007);
        assert_eq!((t.sec(), t.nsec()), (3, 7));
    }

    #[test]
    fn a_pose_keeps_its_frame_position_and_orientation() {
        let wire = proto::geometry::Pose {
            position: proto::geometry::Vector3 { x: 0.1, y: -0.2, z: 0.3 },
            orientation: proto::geometry::Quaternion { x: 0.0, y: 0.0, z: 0.6, w: 0.8 },
        };
        let shown = pose_in_base(5, &wire);
        assert_eq!(shown.frame_id, "base");
        let p = shown.pose.unwrap();
        assert_eq!(p.position, Some(Vector3 { x: 0.1, y: -0.2, z: 0.3 }));
        assert_eq!(p.orientation, Some(Quaternion { x: 0.0, y: 0.0, z: 0.6, w: 0.8 }));
    }
}
