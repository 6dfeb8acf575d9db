//! # rsu-runtime
//!
//! The inference stack of a roadside unit (RSU) that manages an unsignalised intersection with a graph
//! neural network trained by fairness-oriented multi-objective reinforcement learning (Cederle, Fabris,
//! Susto, 2025). Modules follow the data's way:
//!
//! | module | what |
//! |---|---|
//! | [`message`] | V2X wire messages (serde + postcard, COBS framing, wire version 2 with sender, sequence and tag), typed decode errors |
//! | [`auth`] | HMAC-SHA256 frame tags, per-vehicle keys derived from a master key, the operator key |
//! | [`map`] | the intersection: movements, junction entry/exit, conflict points |
//! | [`graph`] | the typed vehicle graph: nodes `[s, v, ã, k]`, 8 relations, edge features `[1/d, χ/π]` |
//! | [`tensor`] | the dense tensor contract of the exported ONNX model (`onnx/README.md`) |
//! | [`weights`] | the actor's parameters as a postcard blob, decoded at compile time into flash |
//! | [`model`] | the [`model::Policy`] trait and the native fixed-size RGCN actor (nalgebra, no heap) |
//! | [`shield`] | the collision-free sanity check before an advisory leaves the RSU |
//! | [`liveness`] | the watcher that notices a junction no longer served, and the FCFS fallback that keeps it live |
//! | [`adversarial`] | policies a broken or hostile model could be (hold, brake, throttle, saturated noise, ω sign flip), for tests |
//! | [`rsu`] | the 100 ms loop over an embedded-io link with an embedded-hal delay |
//! | [`state`] | replay state that survives a restart (operator and advisory sequence numbers) |
//! | [`link`] | an in-memory embedded-io link (benches, fuzzing, host tests) |
//! | `onnx`, `tract` | (feature `tract`, std hosts) read weights out of ONNX files; run the ONNX file with tract |
//!
//! Without the `std` feature the crate is `#![no_std]` and allocation-free. Capacities are const generics
//! (`N` vehicles, `E` edges); the RSU's are [`graph::N_MAX`] = 32 and [`graph::E_MAX`].
#![cfg_attr(not(feature = "std"), no_std)]
#![deny(missing_docs)]
#![deny(unsafe_code)]
// Decoding the 99 169 embedded weights in const eval takes a few million steps.
#![allow(long_running_const_eval)]

#[cfg(target_endian = "big")]
compile_error!("the wire and weight formats are little-endian; big-endian targets are not supported");

pub mod adversarial;
pub mod auth;
pub mod graph;
pub mod link;
pub mod liveness;
pub mod map;
pub mod message;
pub mod model;
pub mod rsu;
pub mod shield;
pub mod state;
pub mod tensor;
pub mod weights;

#[cfg(feature = "tract")]
pub mod onnx;
#[cfg(feature = "tract")]
pub mod tract;
