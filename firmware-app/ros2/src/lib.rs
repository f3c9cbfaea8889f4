//! ROS 2 for endo-edge, spoken over the appliance's own zenoh session exactly as rmw_zenoh
//! does, so that `ros2 topic list`, `ros2 topic echo` and RViz2 on a machine running
//! `rmw_zenoh_cpp` see the appliance as a node.
//!
//! - [`types`]: the Jazzy descriptions of the published types and their RIHS01 hashes,
//!   computed (and tested against the values ROS 2 reports).
//! - [`msg`]: the messages and their CDR payloads (encapsulation header, little endian).
//! - [`names`]: key expressions, liveliness tokens, QoS strings, GIDs and attachments.
//! - [`convert`]: the pipeline's poses, mesh chunks, keyframe images and status as messages,
//!   in metres and the frames `endo_world` and `endo_camera`.
//!
//! The publishing itself (queues, tasks, declarations) lives with the zenoh publisher in
//! `endo-net`; see `docs/or-integration.md` for topics, frames and what differs on Humble and
//! Kilted.
#![forbid(unsafe_code)]

pub mod convert;
pub mod msg;
pub mod names;
pub mod types;
