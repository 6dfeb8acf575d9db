//! The harness's library half: what the `sim-harness` binary and the cross-crate tests share.
#![deny(missing_docs)]

pub mod baselines;
pub mod check;
pub mod closed_loop;
pub mod eval;
pub mod metrics;
pub mod model_file;
pub mod pareto;
pub mod plots;
pub mod scenario;
pub mod scenes;
pub mod serve;
pub mod sumo_map;
pub mod table;
pub mod training;
pub mod xml;

/// This harness as its outputs record it: the crate's version and the fingerprint of the code that decides what
/// a run measures ([`eval::CODE_FINGERPRINT`]), so a result says which code made it.
pub fn harness_version() -> String {
    format!("sim-harness {} (code {})", env!("CARGO_PKG_VERSION"), eval::CODE_FINGERPRINT)
}
