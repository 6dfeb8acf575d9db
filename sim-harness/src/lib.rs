//! The harness's library half: what the `sim-harness` binary and the cross-crate tests share.
#![deny(missing_docs)]

pub mod closed_loop;
pub mod metrics;
pub mod scenario;
pub mod scenes;
pub mod sumo_map;
pub mod traci;
