//! The harness's library half: what the `sim-harness` binary and the cross-crate tests share.
#![deny(missing_docs)]

pub mod scenes;
pub mod sumo_map;
