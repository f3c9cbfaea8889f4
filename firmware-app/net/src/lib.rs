//! The network edge of endo-edge: the zenoh publisher on its tokio runtime, its bounded queues,
//! and the subscriber.
//!
//! The binary wires it in beside the pipeline: the pipeline's sink and the mapper's chunk sink
//! feed one published state, and protocol adapters sit side by side on it.
//!
//! The pipeline core stays synchronous and free of tokio and zenoh. The publisher owns one zenoh
//! session on a tokio multi-thread runtime; the pipeline's threads only ever touch bounded,
//! preallocated hand-over structures (a chunk queue, a pose ring, a one-image mailbox) that never
//! block them, and every replacement or drop there is counted.
//!
//! Key expressions, payloads and attachments are specified in `docs/zenoh-protocol.md`.
#![forbid(unsafe_code)]

pub mod publisher;
pub mod queue;
pub mod subscriber;

use endo_core::frame::Stamp;
use std::path::Path;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// The zenoh configuration used when `publish.zenoh_config` is empty: a peer that listens on
/// loopback only, with multicast scouting off (the text of `config/zenoh/peer-loopback.json5`).
pub const DEFAULT_ZENOH_CONFIG: &str = include_str!("../../../config/zenoh/peer-loopback.json5");

/// Why the network side could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// The zenoh configuration file is missing, unreadable or not valid zenoh configuration.
    #[error("zenoh configuration {file}: {reason}")]
    Config {
        /// The file (or `built-in` for the default).
        file: String,
        /// What is wrong, in zenoh's words.
        reason: String,
    },
    /// The zenoh session could not be opened (for example the listening port is taken).
    #[error("cannot open the zenoh session ({context}): {reason}")]
    Open {
        /// Where its configuration came from.
        context: String,
        /// zenoh's reason.
        reason: String,
    },
    /// A zenoh declaration (publisher, queryable, liveliness token, subscriber) failed.
    #[error("zenoh: cannot declare {what}: {reason}")]
    Declare {
        /// What was being declared.
        what: String,
        /// zenoh's reason.
        reason: String,
    },
    /// The tokio runtime could not be built.
    #[error("cannot start the network runtime: {0}")]
    Runtime(std::io::Error),
    /// A file of the subscriber's output could not be written.
    #[error("cannot write {file}: {source}")]
    Write {
        /// The file.
        file: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Loads a zenoh configuration: `path` when it is not empty, else [`DEFAULT_ZENOH_CONFIG`].
/// Errors name the file and give zenoh's reason (a JSON5 syntax error with its position, an
/// unknown key, an invalid endpoint).
pub fn load_zenoh_config(path: &Path) -> Result<zenoh::Config, NetError> {
    if path.as_os_str().is_empty() {
        return zenoh_config_from_str("built-in (config/zenoh/peer-loopback.json5)", DEFAULT_ZENOH_CONFIG);
    }
    let file = path.display().to_string();
    let text =
        std::fs::read_to_string(path).map_err(|e| NetError::Config { file: file.clone(), reason: e.to_string() })?;
    zenoh_config_from_str(&file, &text)
}

/// Parses zenoh configuration text (JSON5); `file` names it in errors.
pub fn zenoh_config_from_str(file: &str, text: &str) -> Result<zenoh::Config, NetError> {
    let reason = |e: &dyn std::fmt::Display| {
        // zenoh's messages can span lines; one line reads better in a log.
        e.to_string().split_whitespace().collect::<Vec<_>>().join(" ")
    };
    zenoh::Config::from_json5(text).map_err(|e| NetError::Config { file: file.into(), reason: reason(&e) })
}

/// Sets one key of a zenoh configuration from JSON5 text, for overrides such as a listening
/// endpoint; `what` names the override in errors.
pub fn set_zenoh_key(cfg: &mut zenoh::Config, key: &str, json5: &str, what: &str) -> Result<(), NetError> {
    cfg.insert_json5(key, json5)
        .map_err(|e| NetError::Config { file: what.into(), reason: format!("`{key}` = {json5}: {e}") })
}

/// The key expressions of one device.
#[derive(Debug, Clone)]
pub struct Keys {
    /// `endo/<device>`.
    pub root: String,
}

impl Keys {
    /// Keys of `device` (letters, digits, `-` and `_`, as `device.name` is validated).
    pub fn new(device: &str) -> Self {
        Self { root: format!("endo/{device}") }
    }
    /// `endo/<device>/mesh/<chunk>`.
    pub fn mesh(&self, chunk: impl std::fmt::Display) -> String {
        format!("{}/mesh/{chunk}", self.root)
    }
    /// `endo/<device>/mesh/**`, the queryable's key expression.
    pub fn mesh_all(&self) -> String {
        format!("{}/mesh/**", self.root)
    }
    /// `endo/<device>/pose`.
    pub fn pose(&self) -> String {
        format!("{}/pose", self.root)
    }
    /// `endo/<device>/status`.
    pub fn status(&self) -> String {
        format!("{}/status", self.root)
    }
    /// `endo/<device>/keyframe/<id>/image`.
    pub fn keyframe_image(&self, id: u32) -> String {
        format!("{}/keyframe/{id}/image", self.root)
    }
    /// `endo/<device>/alive`, the liveliness token.
    pub fn alive(&self) -> String {
        format!("{}/alive", self.root)
    }
}

/// The attachment of every published sample: which frame it comes from and when that frame
/// was captured. Serialised as a small JSON object (see `docs/zenoh-protocol.md`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WireStamp {
    /// Frame sequence number (for a mesh chunk: the keyframe whose fusion made this version;
    /// for status: the status message's own counter).
    pub seq: u64,
    /// Capture time of that frame, nanoseconds since the Unix epoch on the appliance's clock.
    pub t_capture_unix_ns: u64,
    /// The source's own clock for that frame, seconds (the simulator's time, or the V4L2 buffer
    /// time since the first frame).
    pub t_source_s: f64,
}

impl WireStamp {
    /// The wire form of a frame's stamp (its monotonic capture instant as Unix time).
    pub fn of(s: &Stamp) -> Self {
        Self { seq: s.seq, t_capture_unix_ns: unix_ns_at(s.t_capture), t_source_s: s.t_source_s }
    }

    /// JSON bytes for a zenoh attachment.
    pub fn to_bytes(&self) -> Vec<u8> {
        // A struct of numbers always serialises.
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// Parses an attachment; `None` when it is not a stamp.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        serde_json::from_slice(bytes).ok()
    }
}

/// Nanoseconds since the Unix epoch now.
pub fn unix_ns_now() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// The wall-clock time of a monotonic instant in the past (or now), in Unix nanoseconds.
pub fn unix_ns_at(t: Instant) -> u64 {
    let age = u64::try_from(Instant::now().saturating_duration_since(t).as_nanos()).unwrap_or(u64::MAX);
    unix_ns_now().saturating_sub(age)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_is_a_loopback_peer_without_multicast() {
        let cfg = load_zenoh_config(Path::new("")).expect("built-in config parses");
        let text = format!("{cfg}");
        assert!(text.contains("127.0.0.1:7447"), "{text}");
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/zenoh");
        for name in ["peer-loopback.json5", "client-router.json5", "tls-client.json5"] {
            load_zenoh_config(&file.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn malformed_config_names_the_file() {
        let e = zenoh_config_from_str("bad.json5", "{ mode: \"peer\", listen: { endpoints: [ }").expect_err("syntax");
        assert!(e.to_string().starts_with("zenoh configuration bad.json5: "), "{e}");
        let e = zenoh_config_from_str("bad.json5", "{ mode: \"sideways\" }").expect_err("mode");
        assert!(e.to_string().contains("bad.json5"), "{e}");
        let e = load_zenoh_config(Path::new("/nonexistent/z.json5")).expect_err("missing");
        assert!(e.to_string().contains("/nonexistent/z.json5"), "{e}");
    }

    #[test]
    fn stamp_round_trips() {
        let s = WireStamp::of(&Stamp { seq: 42, t_capture: Instant::now(), t_source_s: 1.25 });
        assert_eq!(WireStamp::from_bytes(&s.to_bytes()), Some(s));
        assert!(WireStamp::from_bytes(b"nope").is_none());
        assert!(s.t_capture_unix_ns > 1_600_000_000_000_000_000);
    }
}
