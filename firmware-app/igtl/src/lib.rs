//! OpenIGTLink for endo-edge: the protocol that 3D Slicer (SlicerOpenIGTLink), PLUS and
//! navigation systems speak, served from the same in-process data as the zenoh publisher.
//!
//! - [`codec`]: the wire format (header, CRC-64, `TRANSFORM`, `POLYDATA`, `IMAGE`, `STATUS`,
//!   `GET_*` requests), small and checked against the protocol's own byte examples.
//! - [`IgtlServer`]: a TCP server that any number of clients (up to `igtl.max_clients`) join
//!   and leave at any time. The camera pose goes out at the frame rate as `TRANSFORM`
//!   (`endo-camera`), every map chunk as a model (`POLYDATA`, device `chunk_<x>_<y>_<z>`,
//!   re-sent when its version changes, sent empty when removed), keyframes as `IMAGE`
//!   (`endo-keyframe`, placed in the camera's view) and the appliance's health as `STATUS`
//!   (`endo-edge`). A client that joins gets the whole current map at once, and `GET_TRANS`,
//!   `GET_POLYDATA`, `GET_IMAGE` and `GET_STATUS` are answered.
//!
//! The pipeline never waits for a client: it leaves the newest pose, image and status in each
//! client's slots and marks changed chunks in the client's set (the newest version is read when
//! the chunk is sent), and one writer thread per client sends. A client that reads nothing for
//! `igtl.client_timeout_s` is disconnected and logged. See `docs/or-integration.md`.

pub mod codec;
mod server;

pub use server::{
    CAMERA_DEVICE, ClientReport, IMAGE_DEVICE, IgtlError, IgtlOptions, IgtlReport, IgtlServer, STATUS_DEVICE,
    chunk_device,
};
