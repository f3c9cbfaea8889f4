//! The enhancer stages of endo-edge, on the keyframe path after the tracker: the bicubic
//! baseline ([`bicubic`]) and OmDF-SR ([`sr`]), each on keyframes or on every Nth frame
//! ([`Cadence`]).
#![forbid(unsafe_code)]

pub mod bicubic;
mod cadence;
pub mod sr;

pub use bicubic::{Bicubic, BicubicEnhancer};
pub use cadence::Cadence;
pub use sr::SrEnhancer;
