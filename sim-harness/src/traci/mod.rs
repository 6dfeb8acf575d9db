//! A TraCI client for SUMO 1.28 (TraCI API version 22), written for the closed loop.
//!
//! - [`Sumo::launch`] starts `sumo` on a free port (`--remote-port P --num-clients 1 --no-step-log true`),
//!   drains its output into a tail buffer (and optionally a log file), connects with retries, sets
//!   TCP_NODELAY and socket timeouts, and checks the API version. Dropping the [`Sumo`] sends close (0x7F)
//!   and ends the process.
//! - [`Sumo::subscribe_junction_context`] subscribes to every vehicle around a junction (0x89, domain
//!   vehicles) and [`Sumo::subscribe_simulation`] to departed / arrived / colliding IDs and collision
//!   details; their results come back in each [`StepResult`].
//! - [`StepBatch`] queues per-vehicle set commands (setSpeed, setSpeedMode, setLaneChangeMode, …);
//!   [`Sumo::step`] sends them and simulationStep in **one** TCP message (one round trip per step); the
//!   step's end time arrives through a simulation subscription to 0x66 that the client sets up itself.
//!
//! Wire facts (big-endian framing, short/extended command lengths, typed values) live in [`codec`]; the
//! reader never panics on malformed input but returns [`TraciError::Protocol`].
//!
//! SUMO 1.28 quirks handled here: subscription results always use the extended command length; the
//! collision-details compound (simulation variable 0x23) announces 1 + 4·n elements while it carries
//! 1 + 9·n, so it is read by its structure rather than its count; a rejected command does not stop SUMO
//! from executing the rest of the message (it also prints "Error: Answered with error to command …");
//! SUMO executes a simulationStep only after all other commands of its message (their answers come first)
//! and drops the connection when one message holds two steps; simulation subscriptions are merged with the
//! earlier ones rather than replaced.

pub mod client;
pub mod codec;
pub mod error;
pub mod ids;
pub mod launch;
pub mod response;

pub use client::{API_VERSION, IoStats, StepBatch, Sumo, free_port};
pub use codec::Value;
pub use error::{CommandFailure, Result, StatusKind, TraciError};
pub use ids::{SPEED_MODE_ALL_CHECKS_OFF, SPEED_MODE_DEFAULT};
pub use launch::{LaunchConfig, SumoBinary, locate_sumo, locate_sumo_in};
pub use response::{Collision, StepResult, SubscriptionResult, VEHICLE_VARS, VarValue, VehicleVars};
