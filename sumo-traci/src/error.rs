//! The one error type of this crate.

use std::path::PathBuf;
use std::time::Duration;

use crate::response::StepResult;

/// The result field of a TraCI status response.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StatusKind {
    /// 0x01: SUMO does not implement the command.
    NotImplemented,
    /// 0xFF: the command failed (unknown object, invalid value, …).
    Error,
    /// Any other non-zero result byte.
    Other(u8),
}

impl StatusKind {
    /// The kind for a non-zero result byte (0x00 is success and has no kind).
    pub fn from_byte(byte: u8) -> Self {
        match byte {
            0x01 => StatusKind::NotImplemented,
            0xFF => StatusKind::Error,
            other => StatusKind::Other(other),
        }
    }
}

impl core::fmt::Display for StatusKind {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            StatusKind::NotImplemented => write!(f, "not implemented"),
            StatusKind::Error => write!(f, "error"),
            StatusKind::Other(b) => write!(f, "status 0x{b:02x}"),
        }
    }
}

/// One command that SUMO answered with a non-OK status.
#[derive(Clone, Debug, PartialEq)]
pub struct CommandFailure {
    /// The command id (e.g. 0xc4 for a vehicle set command).
    pub command: u8,
    /// The variable, for get, set and subscription commands.
    pub variable: Option<u8>,
    /// The object the command addressed (vehicle id, …), if any.
    pub object: Option<String>,
    /// What the result byte said.
    pub kind: StatusKind,
    /// SUMO's description.
    pub description: String,
}

impl core::fmt::Display for CommandFailure {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "command 0x{:02x}", self.command)?;
        if let Some(v) = self.variable {
            write!(f, " variable 0x{v:02x}")?;
        }
        if let Some(o) = &self.object {
            write!(f, " on '{o}'")?;
        }
        write!(f, ": {}: {}", self.kind, self.description)
    }
}

/// Everything that can go wrong between this client and SUMO.
#[derive(Debug)]
pub enum TraciError {
    /// No `sumo` (or `sumo-gui`) binary was found.
    NotFound {
        /// The file name looked for.
        name: String,
        /// Every path looked at.
        looked: Vec<PathBuf>,
    },
    /// SUMO could not be started or did not accept the connection; the message includes the tail of SUMO's
    /// output where there is one.
    Launch(String),
    /// SUMO speaks a TraCI API version other than [`crate::API_VERSION`].
    Version {
        /// The API version SUMO reported.
        api: i32,
        /// SUMO's version string, e.g. "SUMO 1.28.0".
        software: String,
    },
    /// Reading from or writing to the socket failed (connection closed, reset, …).
    Io {
        /// What the client was doing, plus what is known about the SUMO process.
        context: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// SUMO did not answer within the socket timeout.
    Timeout {
        /// What the client was waiting for, plus what is known about the SUMO process.
        context: String,
        /// The timeout that expired.
        after: Duration,
    },
    /// SUMO's bytes do not follow the protocol (or the client was asked to encode something unencodable).
    Protocol(String),
    /// A single command was answered with "not implemented" or "error".
    Command(CommandFailure),
    /// Some commands of a batch were rejected. SUMO carries on with the rest of a message after a failed
    /// command, so the simulation step was normally still performed: its result is in `step`.
    Rejected {
        /// Each rejected command, in the order sent.
        failures: Vec<CommandFailure>,
        /// The result of the step, when the simulationStep itself succeeded.
        step: Option<Box<StepResult>>,
    },
    /// An earlier I/O error or timeout left the connection in an unknown state; no more commands are sent.
    Broken(String),
    /// libsumo (feature `libsumo`): SUMO in this process reported an error, or its step result was unusable;
    /// the message names the call (`starting SUMO: …`, `setSpeed: …`, `simulationStep: …`).
    Libsumo(String),
    /// libsumo (feature `libsumo`): a simulation is already open in this process, and libsumo holds one at
    /// a time.
    LibsumoBusy,
}

impl TraciError {
    /// A protocol error with the given message.
    pub(crate) fn protocol(message: impl Into<String>) -> Self {
        TraciError::Protocol(message.into())
    }
}

impl core::fmt::Display for TraciError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            TraciError::NotFound { name, looked } => {
                write!(f, "{name} not found; looked at ")?;
                if looked.is_empty() {
                    write!(f, "nothing (no SUMO_HOME, no virtual environment, empty PATH)")?;
                }
                for (i, p) in looked.iter().enumerate() {
                    write!(f, "{}{}", if i == 0 { "" } else { ", " }, p.display())?;
                }
                write!(f, "; {}", crate::INSTALL_HINT)
            }
            TraciError::Launch(message) => write!(f, "cannot start SUMO: {message}"),
            TraciError::Version { api, software } => write!(
                f,
                "SUMO ({software}) speaks TraCI API version {api}, this client needs version {}",
                crate::API_VERSION
            ),
            TraciError::Io { context, source } => write!(f, "TraCI I/O error while {context}: {source}"),
            TraciError::Timeout { context, after } => {
                write!(f, "TraCI timeout: no answer from SUMO within {after:?} while {context}")
            }
            TraciError::Protocol(message) => write!(f, "TraCI protocol error: {message}"),
            TraciError::Command(failure) => write!(f, "SUMO rejected {failure}"),
            TraciError::Rejected { failures, step } => {
                write!(f, "SUMO rejected {} command(s) of a batch (", failures.len())?;
                match step {
                    Some(s) => write!(f, "the step to t = {} s was performed", s.time)?,
                    None => write!(f, "no step result")?,
                }
                write!(f, ")")?;
                for failure in failures {
                    write!(f, "; {failure}")?;
                }
                Ok(())
            }
            TraciError::Broken(why) => write!(f, "TraCI connection unusable after an earlier error: {why}"),
            TraciError::Libsumo(message) => write!(f, "{message}"),
            TraciError::LibsumoBusy => write!(
                f,
                "libsumo runs one simulation per process and one is open; use the TraCI client for simulations \
                 side by side"
            ),
        }
    }
}

impl std::error::Error for TraciError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            TraciError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Shorthand for results of this module.
pub type Result<T> = core::result::Result<T, TraciError>;
