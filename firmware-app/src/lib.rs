//! The endo-edge appliance's library side: the network edge (zenoh publisher and subscriber),
//! shared by the `endo-edge` binary and the system tests.
#![forbid(unsafe_code)]

pub mod net;
