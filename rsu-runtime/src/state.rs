//! What an RSU must remember across a restart: replay state that freshness does not bound.
//!
//! Vehicle reports are stamped and refused when not fresh, so a replay of one is caught after a restart
//! too, without stored state. Two sequences have no such bound:
//!
//! - **Operator commands** carry no timestamp. Were the operator's highest sequence number forgotten at a
//!   restart, a recorded `SetOmega` could be replayed to move the trade-off. The RSU stores the number
//!   *before* it applies a command, and refuses a command it could not store
//!   ([`Rejection::NotPersisted`](crate::rsu::Rejection::NotPersisted)): a power cut between the two
//!   steps leaves the command unapplied and still refused as a replay, never applied twice.
//! - **Advisory sequence numbers** must keep increasing across restarts, or a vehicle that checks them sees
//!   the fresh advisories of a restarted RSU as replays. Writing every number would wear flash (320 a second
//!   at 32 vehicles), so the RSU reserves [`ADVISORY_BLOCK`] numbers at a time: it stores the end of the
//!   block it uses, and a restart continues from there, skipping what was left of it.
//!
//! A [`StateStore`] is where the two numbers live: flash on the roadside hardware, a file on a std host
//! (`FileStore`, feature `std`), nothing in simulation and tests ([`Volatile`]).

/// Advisory sequence numbers reserved per write: one write every ~55 minutes at 32 advisories a tick,
/// 10 ticks a second (9 600 writes a year, within a NOR flash sector's 10⁵ erase cycles for a decade).
pub const ADVISORY_BLOCK: u64 = 1 << 20;

/// The replay state that survives a restart.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PersistentState {
    /// Highest operator sequence number accepted (0: none yet).
    pub operator_sequence: u64,
    /// The next boot's first advisory sequence number: no number at or above it has been used.
    pub advisory_sequence: u64,
}

/// Persistent storage for [`PersistentState`].
pub trait StateStore {
    /// Why loading or storing failed.
    type Error: core::fmt::Debug;
    /// The stored state; [`PersistentState::default`] if nothing was ever stored. A store that holds
    /// something it cannot read returns an error, never the default: that would reopen every replay.
    fn load(&mut self) -> Result<PersistentState, Self::Error>;
    /// Stores `state`, durably, before returning `Ok`.
    fn store(&mut self, state: &PersistentState) -> Result<(), Self::Error>;
}

/// No persistence: every start begins from [`PersistentState::default`]. For simulation, tests and
/// targets without a store; an RSU on the road needs a real one.
#[derive(Clone, Copy, Debug, Default)]
pub struct Volatile;

impl StateStore for Volatile {
    type Error = core::convert::Infallible;
    fn load(&mut self) -> Result<PersistentState, Self::Error> {
        Ok(PersistentState::default())
    }
    fn store(&mut self, _: &PersistentState) -> Result<(), Self::Error> {
        Ok(())
    }
}

/// Length of [`PersistentState::to_bytes`].
pub const STATE_LEN: usize = 4 + 1 + 8 + 8;
const MAGIC: [u8; 4] = *b"RSUS";
const VERSION: u8 = 1;

/// Why stored bytes are not a [`PersistentState`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StateFormatError {
    /// Not [`STATE_LEN`] bytes (a truncated or foreign file).
    Length(usize),
    /// Does not start with the magic bytes `RSUS`.
    Magic,
    /// Another format version.
    Version(u8),
}

impl core::fmt::Display for StateFormatError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Length(n) => write!(f, "{n} bytes where an RSU state record has {STATE_LEN}"),
            Self::Magic => write!(f, "not an RSU state record (magic bytes differ)"),
            Self::Version(v) => write!(f, "RSU state format version {v}, this build reads version {VERSION}"),
        }
    }
}

impl core::error::Error for StateFormatError {}

impl PersistentState {
    /// The record a store keeps: magic `RSUS`, format version, then both numbers little-endian.
    pub fn to_bytes(&self) -> [u8; STATE_LEN] {
        let mut out = [0u8; STATE_LEN];
        out[..4].copy_from_slice(&MAGIC);
        out[4] = VERSION;
        out[5..13].copy_from_slice(&self.operator_sequence.to_le_bytes());
        out[13..21].copy_from_slice(&self.advisory_sequence.to_le_bytes());
        out
    }

    /// Reads a record written by [`PersistentState::to_bytes`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, StateFormatError> {
        let record: &[u8; STATE_LEN] = bytes.try_into().map_err(|_| StateFormatError::Length(bytes.len()))?;
        if record[..4] != MAGIC {
            return Err(StateFormatError::Magic);
        }
        if record[4] != VERSION {
            return Err(StateFormatError::Version(record[4]));
        }
        let word = |at: usize| {
            let mut le = [0u8; 8];
            le.copy_from_slice(&record[at..at + 8]);
            u64::from_le_bytes(le)
        };
        Ok(Self { operator_sequence: word(5), advisory_sequence: word(13) })
    }
}

#[cfg(feature = "std")]
pub use file::FileStore;

#[cfg(feature = "std")]
mod file {
    use std::io::Write as _;
    use std::path::{Path, PathBuf};

    use super::{PersistentState, StateStore};

    /// A [`StateStore`] in one file, replaced atomically (write a temporary file beside it, fsync,
    /// rename, fsync the directory), so a crash leaves the old record or the new one, never a torn one.
    #[derive(Clone, Debug)]
    pub struct FileStore {
        path: PathBuf,
    }

    impl FileStore {
        /// A store at `path`; a missing file means nothing was stored yet.
        pub fn new(path: impl Into<PathBuf>) -> Self {
            Self { path: path.into() }
        }

        /// Where the record lives.
        pub fn path(&self) -> &Path {
            &self.path
        }

        fn error(&self, what: &str, e: impl std::fmt::Display) -> std::io::Error {
            std::io::Error::other(format!("RSU state file {}: {what}: {e}", self.path.display()))
        }
    }

    impl StateStore for FileStore {
        type Error = std::io::Error;

        fn load(&mut self) -> Result<PersistentState, Self::Error> {
            match std::fs::read(&self.path) {
                Ok(bytes) => PersistentState::from_bytes(&bytes).map_err(|e| self.error("unreadable", e)),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(PersistentState::default()),
                Err(e) => Err(self.error("cannot read", e)),
            }
        }

        fn store(&mut self, state: &PersistentState) -> Result<(), Self::Error> {
            let name = self.path.file_name().ok_or_else(|| self.error("cannot write", "no file name"))?;
            let mut tmp_name = std::ffi::OsString::from(".");
            tmp_name.push(name);
            tmp_name.push(format!(".tmp-{}", std::process::id()));
            let tmp = self.path.with_file_name(tmp_name);
            let write = || -> std::io::Result<()> {
                let mut file = std::fs::File::create(&tmp)?;
                file.write_all(&state.to_bytes())?;
                file.sync_all()?;
                std::fs::rename(&tmp, &self.path)?;
                // The rename is durable only once the directory entry is.
                let dir = self.path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
                std::fs::File::open(dir)?.sync_all()
            };
            write().map_err(|e| {
                let _ = std::fs::remove_file(&tmp);
                self.error("cannot write", e)
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_round_trips_and_bad_records_are_named() {
        let state = PersistentState { operator_sequence: 7, advisory_sequence: 3 << 40 };
        assert_eq!(PersistentState::from_bytes(&state.to_bytes()), Ok(state));
        let bytes = state.to_bytes();
        assert_eq!(PersistentState::from_bytes(&bytes[..20]), Err(StateFormatError::Length(20)));
        assert_eq!(PersistentState::from_bytes(&[]), Err(StateFormatError::Length(0)));
        let mut foreign = bytes;
        foreign[0] = b'X';
        assert_eq!(PersistentState::from_bytes(&foreign), Err(StateFormatError::Magic));
        let mut newer = bytes;
        newer[4] = 2;
        assert_eq!(PersistentState::from_bytes(&newer), Err(StateFormatError::Version(2)));
    }

    #[cfg(feature = "std")]
    #[test]
    fn a_file_store_starts_empty_keeps_what_it_stored_and_refuses_a_corrupt_file() {
        let dir = std::env::temp_dir().join(format!("rsu-state-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("state");
        let _ = std::fs::remove_file(&path);
        let mut store = FileStore::new(&path);
        assert_eq!(store.load().unwrap(), PersistentState::default());
        let state = PersistentState { operator_sequence: 12, advisory_sequence: ADVISORY_BLOCK };
        store.store(&state).unwrap();
        assert_eq!(FileStore::new(&path).load().unwrap(), state);
        // No temporary file is left behind.
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::write(&path, b"RSUS\x01short").unwrap();
        let e = store.load().unwrap_err().to_string();
        assert!(e.contains("state") && e.contains("10 bytes"), "{e}");
        // A directory where the file should be: a clear write error, not a panic.
        let mut blocked = FileStore::new(&dir);
        assert!(blocked.store(&state).unwrap_err().to_string().contains("cannot write"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
