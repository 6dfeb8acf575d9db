//! A TraCI client for [SUMO](https://eclipse.dev/sumo/) 1.28 (TraCI API version 22), with SUMO's in-process
//! library libsumo as a second backend (feature `libsumo`).
//!
//! - [`Sumo::launch`] starts `sumo` on a free port (`--remote-port P --num-clients 1 --no-step-log true`),
//!   drains its output into a tail buffer (and optionally a log file), connects with retries, sets
//!   TCP_NODELAY and socket timeouts, and checks the API version. Dropping the [`Sumo`] sends close (0x7F)
//!   and ends the process. [`Sumo::connect`] attaches to a SUMO started elsewhere.
//! - [`Sumo::subscribe_junction_context`] subscribes to every vehicle around a junction (0x89, domain
//!   vehicles), [`Sumo::subscribe_vehicle`] to one vehicle, and [`Sumo::subscribe_simulation`] to departed /
//!   arrived / colliding IDs and collision details; their results come back in each [`StepResult`].
//! - [`StepBatch`] queues per-vehicle set commands (setSpeed, setSpeedMode, setLaneChangeMode, …);
//!   [`Sumo::step`] sends them and simulationStep in **one** TCP message (one round trip per step); the
//!   step's end time arrives through a simulation subscription to 0x66 that the client sets up itself.
//! - [`Sumo::get`] and [`Sumo::set`] send any get or set command (ids in [`ids`], values as [`Value`]).
//! - `libsumo::Libsumo` (feature `libsumo`) runs SUMO inside this process and returns the same
//!   [`StepResult`] per step, without a socket.
//!
//! Wire facts (big-endian framing, short/extended command lengths, typed values) live in [`codec`]; the
//! reader never panics on malformed input but returns [`TraciError::Protocol`]. Every fallible call returns
//! [`TraciError`].
//!
//! SUMO 1.28 quirks handled here: subscription results always use the extended command length; the
//! collision-details compound (simulation variable 0x23) announces 1 + 4·n elements while it carries
//! 1 + 9·n, so it is read by its structure rather than its count; a rejected command does not stop SUMO
//! from executing the rest of the message (it also prints "Error: Answered with error to command …");
//! SUMO executes a simulationStep only after all other commands of its message (their answers come first)
//! and drops the connection when one message holds two steps; simulation subscriptions are merged with the
//! earlier ones rather than replaced.
//!
//! ```
//! use sumo_traci::{LaunchConfig, StepBatch};
//!
//! // What `Sumo::launch` would run (the port is chosen at launch).
//! let config = LaunchConfig::new().net_file("road.net.xml").route_files("road.rou.xml").step_length(0.1);
//! let args = config.command_line(4242)?;
//! assert_eq!(args[..4], ["-n", "road.net.xml", "-r", "road.rou.xml"]);
//! assert!(args.iter().any(|a| a == "--remote-port"));
//!
//! // Commands that go with the next step, in one message.
//! let mut batch = StepBatch::new();
//! batch.set_speed_mode("car0", sumo_traci::SPEED_MODE_ALL_CHECKS_OFF).set_speed("car0", 10.0);
//! assert_eq!(batch.len(), 2);
//! # Ok::<(), sumo_traci::TraciError>(())
//! ```
#![deny(missing_docs)]

pub mod client;
pub mod codec;
pub mod error;
pub mod ids;
pub mod launch;
#[cfg(feature = "libsumo")]
pub mod libsumo;
pub mod response;

pub use client::{API_VERSION, IoStats, StepBatch, Sumo, free_port};
pub use codec::Value;
pub use error::{CommandFailure, Result, StatusKind, TraciError};
pub use ids::{SPEED_MODE_ALL_CHECKS_OFF, SPEED_MODE_DEFAULT};
pub use launch::{INSTALL_HINT, LaunchConfig, SumoBinary, ToolSearch, locate_sumo, locate_sumo_in};
pub use response::{Collision, StepResult, SubscriptionResult, VEHICLE_VARS, VarValue, VehicleVars};
