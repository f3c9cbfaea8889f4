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

#[cfg(feature = "transport")]
pub mod publisher;
pub mod queue;
pub mod subscriber;

use endo_core::frame::Stamp;
#[cfg(feature = "transport")]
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
    /// The configuration listens beyond loopback without TLS.
    #[error(
        "{context}: listens on {endpoints} without TLS, so anyone on that network could read the video, \
         poses and map; use a tls/ endpoint (see config/zenoh/tls-server.json5) or set \
         publish.allow_plaintext = true"
    )]
    Plaintext {
        /// Where the configuration came from.
        context: String,
        /// The exposed endpoints.
        endpoints: String,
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
#[cfg(feature = "transport")]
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
#[cfg(feature = "transport")]
pub fn zenoh_config_from_str(file: &str, text: &str) -> Result<zenoh::Config, NetError> {
    let reason = |e: &dyn std::fmt::Display| {
        // zenoh's messages can span lines; one line reads better in a log.
        e.to_string().split_whitespace().collect::<Vec<_>>().join(" ")
    };
    zenoh::Config::from_json5(text).map_err(|e| NetError::Config { file: file.into(), reason: reason(&e) })
}

/// Sets one key of a zenoh configuration from JSON5 text, for overrides such as a listening
/// endpoint; `what` names the override in errors.
#[cfg(feature = "transport")]
pub fn set_zenoh_key(cfg: &mut zenoh::Config, key: &str, json5: &str, what: &str) -> Result<(), NetError> {
    cfg.insert_json5(key, json5)
        .map_err(|e| NetError::Config { file: what.into(), reason: format!("`{key}` = {json5}: {e}") })
}

/// zenoh's transports that carry plain text over a network (TLS and QUIC are encrypted and
/// authenticated; Unix sockets never leave the machine; others zenoh refuses itself).
#[cfg(feature = "transport")]
const PLAIN: [&str; 3] = ["tcp", "udp", "ws"];

/// The endpoints (`proto/address`) listed under `key` of a zenoh configuration for its mode:
/// a list, or a map per mode (`{ router: [...], peer: [...] }`, zenoh's defaults included).
#[cfg(feature = "transport")]
fn endpoints(cfg: &zenoh::Config, key: &str) -> Vec<String> {
    fn collect(v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::String(s) => out.push(s.clone()),
            serde_json::Value::Array(a) => a.iter().for_each(|v| collect(v, out)),
            _ => {}
        }
    }
    let mode = cfg.get_json("mode").ok().map(|m| m.trim().trim_matches('"').to_string());
    let mode = mode.filter(|m| !m.is_empty() && m != "null").unwrap_or_else(|| "peer".into());
    let mut out = Vec::new();
    if let Ok(text) = cfg.get_json(key)
        && let Ok(v) = serde_json::from_str::<serde_json::Value>(&text)
    {
        match &v {
            serde_json::Value::Object(m) => {
                if let Some(v) = m.get(&mode) {
                    collect(v, &mut out);
                }
            }
            v => collect(v, &mut out),
        }
    }
    out
}

/// True when an endpoint's address is on this machine only (`127.0.0.0/8`, `::1`, `localhost`).
pub fn is_loopback_endpoint(endpoint: &str) -> bool {
    let address = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    // Drop zenoh's `?metadata` and `#config` parts.
    let address = address.split(['?', '#']).next().unwrap_or(address);
    let host = match address.rsplit_once(':') {
        Some((h, port)) if port.chars().all(|c| c.is_ascii_digit()) => h,
        _ => address,
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.eq_ignore_ascii_case("localhost") {
        return true;
    }
    host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// The listening endpoints that would carry plain text beyond this machine.
#[cfg(feature = "transport")]
pub fn plaintext_exposure(cfg: &zenoh::Config) -> Vec<String> {
    endpoints(cfg, "listen/endpoints")
        .into_iter()
        .filter(|e| {
            let proto = e.split_once('/').map_or("", |(p, _)| p);
            PLAIN.contains(&proto) && !is_loopback_endpoint(e)
        })
        .collect()
}

/// Refuses a zenoh configuration that listens beyond loopback without TLS, unless
/// `allow_plaintext` (`publish.allow_plaintext`), then warns for each such endpoint. Plain-text
/// connections to a router beyond loopback are warned about too.
#[cfg(feature = "transport")]
pub fn check_exposure(cfg: &zenoh::Config, source: &str, allow_plaintext: bool) -> Result<(), NetError> {
    let exposed = plaintext_exposure(cfg);
    if !exposed.is_empty() {
        if !allow_plaintext {
            return Err(NetError::Plaintext { context: source.to_string(), endpoints: exposed.join(", ") });
        }
        for e in &exposed {
            tracing::warn!(endpoint = %e, "LISTENING WITHOUT TLS beyond this machine (publish.allow_plaintext = true): anyone on that network can read the video, poses and map");
        }
    }
    for e in endpoints(cfg, "connect/endpoints") {
        let proto = e.split_once('/').map_or("", |(p, _)| p);
        if PLAIN.contains(&proto) && !is_loopback_endpoint(&e) {
            tracing::warn!(endpoint = %e, "connecting without TLS: the router link is plain text");
        }
    }
    Ok(())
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
    #[cfg(feature = "transport")]
    fn default_config_is_a_loopback_peer_without_multicast() {
        let cfg = load_zenoh_config(Path::new("")).expect("built-in config parses");
        let text = format!("{cfg}");
        assert!(text.contains("127.0.0.1:7447"), "{text}");
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/zenoh");
        for name in [
            "peer-loopback.json5",
            "client-router.json5",
            "tls-client.json5",
            "tls-server.json5",
            "viewer-client.json5",
        ] {
            load_zenoh_config(&file.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    #[cfg(feature = "transport")]
    fn malformed_config_names_the_file() {
        let e = zenoh_config_from_str("bad.json5", "{ mode: \"peer\", listen: { endpoints: [ }").expect_err("syntax");
        assert!(e.to_string().starts_with("zenoh configuration bad.json5: "), "{e}");
        let e = zenoh_config_from_str("bad.json5", "{ mode: \"sideways\" }").expect_err("mode");
        assert!(e.to_string().contains("bad.json5"), "{e}");
        let e = load_zenoh_config(Path::new("/nonexistent/z.json5")).expect_err("missing");
        assert!(e.to_string().contains("/nonexistent/z.json5"), "{e}");
    }

    #[test]
    #[cfg(feature = "transport")]
    fn plaintext_beyond_loopback_is_refused_unless_allowed() {
        for (e, lo) in [
            ("tcp/127.0.0.1:7447", true),
            ("tcp/127.4.5.6:1", true),
            ("tcp/[::1]:7447", true),
            ("tcp/localhost:7447", true),
            ("tcp/0.0.0.0:7447", false),
            ("tcp/[::]:7447", false),
            ("tcp/192.168.10.2:7447", false),
            ("udp/10.0.0.1:7447", false),
            ("tcp/or-router.example:7447", false),
            ("tcp/127.0.0.1:7447#iface=lo", true),
        ] {
            assert_eq!(is_loopback_endpoint(e), lo, "{e}");
        }
        let built_in = load_zenoh_config(Path::new("")).expect("parses");
        assert!(plaintext_exposure(&built_in).is_empty());
        assert!(check_exposure(&built_in, "built-in", false).is_ok());
        let mut open = built_in.clone();
        set_zenoh_key(&mut open, "listen/endpoints", r#"["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7448"]"#, "t")
            .expect("set");
        assert_eq!(plaintext_exposure(&open), vec!["tcp/0.0.0.0:7448".to_string()]);
        let e = check_exposure(&open, "t.json5", false).expect_err("refused").to_string();
        assert!(e.starts_with("t.json5: listens on tcp/0.0.0.0:7448 without TLS"), "{e}");
        assert!(e.contains("publish.allow_plaintext = true"), "{e}");
        assert!(check_exposure(&open, "t.json5", true).is_ok(), "allowed explicitly");
        let mut client = built_in.clone();
        set_zenoh_key(&mut client, "mode", r#""client""#, "t").expect("set");
        set_zenoh_key(&mut client, "listen/endpoints", r#"{ router: ["tcp/[::]:7447"], peer: ["tcp/[::]:0"] }"#, "t")
            .expect("set");
        assert!(plaintext_exposure(&client).is_empty(), "a client listens on nothing here");
        let mut per_mode = built_in.clone();
        set_zenoh_key(
            &mut per_mode,
            "listen/endpoints",
            r#"{ peer: ["tcp/10.1.1.1:7447"], router: ["tls/10.1.1.1:7448"] }"#,
            "t",
        )
        .expect("set");
        assert_eq!(plaintext_exposure(&per_mode), vec!["tcp/10.1.1.1:7447".to_string()]);
        let mut tls = built_in;
        set_zenoh_key(&mut tls, "listen/endpoints", r#"["tls/0.0.0.0:7447"]"#, "t").expect("set");
        assert!(plaintext_exposure(&tls).is_empty());
    }

    #[test]
    fn stamp_round_trips() {
        let s = WireStamp::of(&Stamp { seq: 42, t_capture: Instant::now(), t_source_s: 1.25 });
        assert_eq!(WireStamp::from_bytes(&s.to_bytes()), Some(s));
        assert!(WireStamp::from_bytes(b"nope").is_none());
        assert!(s.t_capture_unix_ns > 1_600_000_000_000_000_000);
    }
}
