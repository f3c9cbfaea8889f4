//! rmw_zenoh's names: topic key expressions, liveliness tokens, QoS strings, GIDs and the
//! attachment of every sample, as rmw_zenoh_cpp (Jazzy, 0.2.4 and later) writes them.
//!
//! - Topic key: `<domain>/<topic without its leading slash>/<DDS type name>/<type hash>`,
//!   e.g. `0/endo/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_10f3…`.
//! - Node token: `@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>`;
//!   publisher token: `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/<enclave>/<namespace>/
//!   <node>/<topic>/<DDS type name>/<type hash>/<QoS>`, where every `/` inside a name is
//!   written `%` (so the empty namespace `/` is `%`).
//! - QoS: `reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns`,
//!   each value left empty where it equals rmw_zenoh's default (reliable, transient local,
//!   keep last, depth 42, infinite durations, automatic liveliness).
//! - GID: the XXH3 128-bit hash of the publisher's liveliness key, low 64 bits first.
//! - Attachment: zenoh-ext serialization of (sequence number `i64`, source timestamp `i64` in
//!   ns since the Unix epoch, GID `[u8; 16]`), positional since rmw_zenoh 0.2.4 (earlier
//!   releases put a label string before each field).

use zenoh::bytes::ZBytes;

/// The liveliness tokens' key space.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// A ROS name with its slashes written `%`, as tokens carry it.
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// The QoS a publisher offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Reliable (else best effort).
    pub reliable: bool,
    /// Transient local (else volatile).
    pub transient_local: bool,
    /// History depth (keep last).
    pub depth: u32,
}

impl Qos {
    /// Reliable, volatile, keep last 10: rclcpp's default for publishers.
    pub const DEFAULT: Qos = Qos { reliable: true, transient_local: false, depth: 10 };

    /// The QoS part of a liveliness token.
    pub fn encode(&self) -> String {
        // RMW enum values: reliability RELIABLE 1, BEST_EFFORT 2; durability TRANSIENT_LOCAL 1,
        // VOLATILE 2. Empty where the value is rmw_zenoh's default.
        let reliability = if self.reliable { String::new() } else { "2".into() };
        let durability = if self.transient_local { String::new() } else { "2".into() };
        let depth = if self.depth == 42 { String::new() } else { self.depth.to_string() };
        format!("{reliability}:{durability}:,{depth}:,:,:,,")
    }
}

/// The node all topics belong to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    /// ROS domain id.
    pub domain: u32,
    /// The zenoh session's id, as zenoh writes it.
    pub zid: String,
    /// The node's id within the session.
    pub id: u32,
    /// Namespace (`/` or `/a/b`).
    pub namespace: String,
    /// Node name.
    pub name: String,
}

impl Node {
    /// The node's liveliness token.
    pub fn liveliness_key(&self) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{}/NN/%/{}/{}",
            self.domain,
            self.zid,
            self.id,
            self.id,
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// A topic name resolved in the node's namespace: absolute names stay, relative ones get
    /// the namespace in front.
    pub fn resolve(&self, topic: &str) -> String {
        if topic.starts_with('/') {
            topic.to_string()
        } else if self.namespace == "/" {
            format!("/{topic}")
        } else {
            format!("{}/{topic}", self.namespace)
        }
    }
}

/// One publisher of the node.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint {
    /// The node.
    pub node: Node,
    /// Entity id within the session.
    pub id: u32,
    /// The fully qualified topic name (`/endo/pose`).
    pub topic: String,
    /// The DDS type name (`geometry_msgs::msg::dds_::PoseStamped_`).
    pub dds_type: String,
    /// The type hash (`RIHS01_…`).
    pub type_hash: String,
    /// Offered QoS.
    pub qos: Qos,
}

impl Endpoint {
    /// The key expression samples are put on.
    pub fn key_expr(&self) -> String {
        let topic = self.topic.trim_start_matches('/').trim_end_matches('/');
        format!("{}/{topic}/{}/{}", self.node.domain, self.dds_type, self.type_hash)
    }

    /// The publisher's liveliness token.
    pub fn liveliness_key(&self) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{}/MP/%/{}/{}/{}/{}/{}/{}",
            self.node.domain,
            self.node.zid,
            self.node.id,
            self.id,
            mangle(&self.node.namespace),
            mangle(&self.node.name),
            mangle(&self.topic),
            mangle(&self.dds_type),
            mangle(&self.type_hash),
            self.qos.encode()
        )
    }

    /// The publisher's GID: XXH3-128 of its liveliness key, low half first.
    pub fn gid(&self) -> [u8; 16] {
        xxhash_rust::xxh3::xxh3_128(self.liveliness_key().as_bytes()).to_le_bytes()
    }
}

/// The attachment of one sample.
pub fn attachment(sequence_number: i64, source_timestamp_ns: i64, gid: &[u8; 16]) -> ZBytes {
    let mut s = zenoh_ext::ZSerializer::new();
    s.serialize(sequence_number);
    s.serialize(source_timestamp_ns);
    s.serialize(*gid);
    s.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node() -> Node {
        Node { domain: 0, zid: "1f2e3d".into(), id: 0, namespace: "/endo".into(), name: "endo_edge".into() }
    }

    #[test]
    fn keys_and_tokens_follow_rmw_zenoh() {
        let e = Endpoint {
            node: node(),
            id: 3,
            topic: node().resolve("pose"),
            dds_type: "geometry_msgs::msg::dds_::PoseStamped_".into(),
            type_hash: "RIHS01_ab".into(),
            qos: Qos::DEFAULT,
        };
        assert_eq!(e.key_expr(), "0/endo/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_ab");
        assert_eq!(
            e.liveliness_key(),
            "@ros2_lv/0/1f2e3d/0/3/MP/%/%endo/endo_edge/%endo%pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_ab/:2:,10:,:,:,,"
        );
        assert_eq!(node().liveliness_key(), "@ros2_lv/0/1f2e3d/0/0/NN/%/%endo/endo_edge");
        let root = Node { namespace: "/".into(), ..node() };
        assert_eq!(root.liveliness_key(), "@ros2_lv/0/1f2e3d/0/0/NN/%/%/endo_edge");
        assert_eq!(root.resolve("pose"), "/pose");
        assert_eq!(node().resolve("/tf"), "/tf");
        // rmw_zenoh's defaults are left empty.
        assert_eq!(Qos { reliable: true, transient_local: true, depth: 42 }.encode(), "::,:,:,:,,");
        assert_eq!(Qos { reliable: false, transient_local: false, depth: 1 }.encode(), "2:2:,1:,:,:,,");
        // The GID depends on the whole token.
        let other = Endpoint { id: 4, ..e.clone() };
        assert_ne!(e.gid(), other.gid());
    }

    #[test]
    fn attachment_is_two_i64_and_a_length_prefixed_gid() {
        let gid: [u8; 16] = std::array::from_fn(|i| i as u8);
        let a = attachment(7, 1_700_000_000_000_000_000, &gid).to_bytes().into_owned();
        let mut want = 7i64.to_le_bytes().to_vec();
        want.extend_from_slice(&1_700_000_000_000_000_000i64.to_le_bytes());
        want.push(16);
        want.extend_from_slice(&gid);
        assert_eq!(a, want);
    }
}
