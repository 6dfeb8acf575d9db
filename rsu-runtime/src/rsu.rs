//! The RSU loop: one tick per 100 ms over an embedded-io byte link. Read framed reports and operator
//! commands, authenticate them, keep the latest plausible report per vehicle, build the graph, infer, take
//! over the vehicles the policy starves ([`crate::liveness`]), shield, write authenticated advisories.
//!
//! Time comes from a [`Clock`] (embedded-hal 1.0 has none) and waiting from an embedded-hal
//! [`DelayNs`]. All state has fixed capacity: `N` controlled vehicles, `E` edges, `T` tracked vehicles.
//!
//! # What a frame must pass
//!
//! [`Rsu::accept`] refuses a frame with a typed [`Rejection`], counted in [`RsuStats`], and keeps serving
//! every other vehicle. In order: it decodes with valid fields ([`DecodeError`]); it is not an advisory (an
//! echo or another RSU's); its tag is not all zeros (unauthenticated) and verifies under the key of the
//! sender it names (else tampered); that sender may send it (only vehicle `v` reports about `v`, only the
//! operator commands: else wrong key); a report's timestamp is within `max_report_age_ms` behind and
//! `max_clock_skew_ms` ahead of the RSU's clock (not fresh); its sequence number is above the sender's last
//! (replayed); the table has room for a new sender (table full); its path is known, its position lies on the
//! path and its coordinates on the map (implausible); its timestamp does not go back and its position did not
//! jump further than `max_speed_mps · Δt + jump_margin_m` since the vehicle's last report.
//!
//! Replays are caught with bounded state because freshness bounds them: a sender's last sequence number is
//! kept for `max_report_age_ms + max_clock_skew_ms` after its last frame, and a replay of anything older is
//! not fresh. (Vehicles and RSU share a time base, GNSS time in the field, as IEEE 1609.2's freshness
//! checks assume.) Operator commands carry no timestamp: the operator's sequence number is stored in the
//! RSU's [`StateStore`] before a command is applied, so it survives restarts (see [`crate::state`]), and so
//! does the advisory sequence.
//!
//! Two reports of one vehicle in one tick: the later one (higher sequence) wins, the earlier is counted as
//! superseded; a verbatim duplicate is a replay.

use embedded_hal::delay::DelayNs;
use embedded_io::{Read, ReadReady, Write};
use heapless::Vec;

use crate::auth::KeySet;
use crate::graph::{Graph, GraphError, Vehicle, select_nearest};
use crate::liveness::{Liveness, LivenessConfig};
use crate::map::IntersectionMap;
use crate::message::{
    Advisory, AdvisoryKind, DecodeError, Decoded, Field, Frame, FrameAccumulator, LocalPlanningReason,
    MAX_COBS_FRAME_LEN, MAX_SPEED_MPS, Message, OperatorCommand, Sender, VehicleReport, encode_cobs_frame,
};
use crate::model::Policy;
use crate::shield::{Shield, ShieldConfig, Verdict};
use crate::state::{ADVISORY_BLOCK, PersistentState, StateStore, Volatile};

/// Most ω presets (deployable Pareto policies) an RSU holds.
pub const MAX_POLICIES: usize = 16;

/// How far a reported position may lie before the path's start or beyond its end, m (positioning noise).
pub const PATH_MARGIN_M: f32 = 10.0;
/// How far outside the map a reported coordinate may lie, m: the map spans ± its longest path.
pub const MAP_MARGIN_M: f32 = 50.0;

/// A monotonic millisecond clock.
pub trait Clock {
    /// Milliseconds since an arbitrary start; never decreases.
    fn now_ms(&mut self) -> u64;
}

/// Loop parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RsuConfig {
    /// Tick period, ms.
    pub period_ms: u32,
    /// A vehicle silent for longer than this is dropped, ms.
    pub stale_after_ms: u64,
    /// Validity of an acceleration advisory, ms.
    pub advisory_valid_ms: u16,
    /// Most bytes read from the link in one tick (bounds the tick's time under a flood).
    pub max_read_per_tick: usize,
    /// Initial ω.
    pub omega: f32,
    /// Run the safety shield. Off only for measuring what the policy alone does (`--shield off`):
    /// accelerations are then just clamped, and NaN or infinite outputs still become local planning.
    pub shield: bool,
    /// A report stamped more than this before the RSU's clock is refused, ms. Bounds how long a sender's
    /// sequence number must be remembered to catch every replay.
    pub max_report_age_ms: u64,
    /// How far ahead of the RSU's clock a report may be stamped, ms (clock skew of the senders).
    pub max_clock_skew_ms: u64,
    /// Fastest plausible vehicle, m/s, for the position-jump check.
    pub max_speed_mps: f32,
    /// Positioning noise allowed on top of `max_speed_mps · Δt` in the position-jump check, m.
    pub jump_margin_m: f32,
    /// The liveness watcher and its fallback rule ([`crate::liveness`]): on by default, whatever the policy.
    pub liveness: LivenessConfig,
}

impl Default for RsuConfig {
    fn default() -> Self {
        Self {
            period_ms: 100,
            stale_after_ms: 500,
            advisory_valid_ms: 200,
            max_read_per_tick: 16 * 1024,
            omega: 0.5,
            shield: true,
            max_report_age_ms: 1000,
            max_clock_skew_ms: 200,
            max_speed_mps: MAX_SPEED_MPS,
            jump_margin_m: 5.0,
            liveness: LivenessConfig::default(),
        }
    }
}

/// Counters of everything the RSU did or refused. Each [`Rejection`] has its own counter.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RsuStats {
    /// Ticks run.
    pub ticks: u64,
    /// Vehicle reports accepted.
    pub reports: u64,
    /// Frames rejected by the decoder (all [`DecodeError`]s, the two below included), and advisories
    /// received (echoes of our own, or another RSU's).
    pub rejected_frames: u64,
    /// Of `rejected_frames`: frames of another wire version.
    pub rejected_version: u64,
    /// Of `rejected_frames`: frames with a NaN, infinite or out-of-range field.
    pub rejected_invalid_field: u64,
    /// Frames with an all-zero tag.
    pub rejected_unauthenticated: u64,
    /// Frames whose tag does not verify under the named sender's key (altered, or forged).
    pub rejected_tampered: u64,
    /// Authentic frames their sender may not send: a report about another vehicle, a command not under
    /// the operator key.
    pub rejected_wrong_key: u64,
    /// Authentic frames with a sequence number not above the sender's last.
    pub rejected_replayed: u64,
    /// Reports stamped too far in the past or the future.
    pub rejected_not_fresh: u64,
    /// Reports on a path the map lacks.
    pub rejected_unknown_path: u64,
    /// Reports placed off their path or off the map.
    pub rejected_implausible: u64,
    /// Reports stamped earlier than the vehicle's last.
    pub rejected_time_backwards: u64,
    /// Reports further from the vehicle's last than it could have driven.
    pub rejected_jump: u64,
    /// Reports from a new vehicle refused because the tracking table was full.
    pub rejected_table_full: u64,
    /// Accepted reports that replaced one of the same vehicle received in the same tick.
    pub superseded: u64,
    /// Operator commands applied.
    pub operator_commands: u64,
    /// Operator commands refused (unknown policy index).
    pub rejected_operator: u64,
    /// Authentic operator commands refused because their sequence number could not be stored.
    pub rejected_unpersisted: u64,
    /// Failed writes of the advisory sequence reservation (advisories go on; after a restart a vehicle
    /// may then see reused numbers and plan locally until they pass its last).
    pub state_store_failures: u64,
    /// Vehicles dropped for silence.
    pub stale_dropped: u64,
    /// Local-planning advisories for vehicles beyond the `N` nearest the junction.
    pub over_capacity: u64,
    /// Acceleration advisories sent.
    pub advised: u64,
    /// Of `advised`: a safe alternative the shield chose because the policy's proposal failed it.
    pub substituted: u64,
    /// Of `advised`: options safe for the shield's grace time but not its whole horizon, none being (the
    /// conflict is left to the coming ticks).
    pub deferred: u64,
    /// Of `advised`: vehicles inside the junction with no option safe for the grace time, given the one that
    /// stays safe longest instead of local planning there. Nonzero means the shield met a scene it could not
    /// keep safe.
    pub held_in_junction: u64,
    /// Local-planning advisories sent.
    pub local_planning: u64,
    /// Vehicles the liveness watcher took over from the policy ([`crate::liveness`]; each entry counted).
    pub liveness_entries: u64,
    /// Junction-wide stalls the watcher detected (vehicles waiting, none through the box for its bound).
    pub liveness_junction_stalls: u64,
    /// Proposals the liveness fallback rule wrote instead of the policy's (vehicle-steps), the shield still
    /// filtering each.
    pub liveness_vehicle_steps: u64,
    /// Of `liveness_vehicle_steps`: vehicles the policy drives, told to stop at the line for a fallback one.
    pub liveness_concerned_steps: u64,
}

/// Why [`Rsu::accept`] refused a frame. Every variant is counted in [`RsuStats`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejection {
    /// The bytes did not decode, or a field is invalid.
    Decode(DecodeError),
    /// An advisory: the RSU sends those, it does not take them.
    Echo,
    /// All-zero tag.
    Unauthenticated,
    /// The tag does not verify under the named sender's key.
    Tampered,
    /// Authentic, but its sender may not send this message.
    WrongKey,
    /// Sequence number not above the sender's last.
    Replayed,
    /// Timestamp outside the freshness window.
    NotFresh,
    /// A new sender, and no room in the tracking table.
    TableFull,
    /// The report's path is not on the map.
    UnknownPath,
    /// Position off the path ([`Field::Position`]) or coordinates off the map ([`Field::Coordinates`]).
    Implausible(Field),
    /// Timestamp earlier than the vehicle's last.
    TimeBackwards,
    /// Position jumped further than the vehicle could drive.
    Jump,
    /// `SelectPolicy` with an index the RSU has no policy for.
    UnknownPolicy,
    /// An operator command whose sequence number the [`StateStore`] failed to store: applying it would
    /// let it be replayed after a restart.
    NotPersisted,
}

impl core::fmt::Display for Rejection {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Rejection::Decode(e) => write!(f, "{e}"),
            Rejection::Echo => write!(f, "an advisory sent to the RSU (it sends advisories, it does not take them)"),
            Rejection::Unauthenticated => write!(f, "unauthenticated frame (all-zero tag)"),
            Rejection::Tampered => write!(f, "tag does not verify under the sender's key"),
            Rejection::WrongKey => write!(f, "authentic, but the sender may not send this message"),
            Rejection::Replayed => write!(f, "replayed frame (sequence number not above the sender's last)"),
            Rejection::NotFresh => write!(f, "timestamp outside the freshness window"),
            Rejection::TableFull => write!(f, "new sender, and the tracking table is full"),
            Rejection::UnknownPath => write!(f, "the report's path is not on the map"),
            Rejection::Implausible(field) => write!(f, "implausible {field:?}: off the path or off the map"),
            Rejection::TimeBackwards => write!(f, "timestamp earlier than the vehicle's last"),
            Rejection::Jump => write!(f, "position jumped further than the vehicle could drive"),
            Rejection::UnknownPolicy => write!(f, "SelectPolicy names a policy the RSU does not have"),
            Rejection::NotPersisted => {
                write!(f, "operator command refused: its sequence number could not be stored")
            }
        }
    }
}

impl core::error::Error for Rejection {
    fn source(&self) -> Option<&(dyn core::error::Error + 'static)> {
        match self {
            Rejection::Decode(e) => Some(e),
            _ => None,
        }
    }
}

/// The latest accepted report of a vehicle.
#[derive(Clone, Copy, Debug)]
struct Track {
    report: VehicleReport,
    received_ms: u64,
}

/// What the RSU remembers of one vehicle: its replay state, and its track while it is not stale.
#[derive(Clone, Copy, Debug)]
struct Peer {
    id: u32,
    /// Highest sequence number accepted.
    sequence: u64,
    /// RSU time of the last authentic frame, ms.
    last_ms: u64,
    track: Option<Track>,
}

/// What one tick did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TickSummary {
    /// Vehicles in the graph.
    pub controlled: usize,
    /// Acceleration advisories written.
    pub advised: usize,
    /// Local-planning advisories written.
    pub local_planning: usize,
}

/// Why a tick failed.
#[derive(Debug)]
pub enum RsuError<E> {
    /// The link failed.
    Link(E),
}

impl<E: core::fmt::Display> core::fmt::Display for RsuError<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            RsuError::Link(e) => write!(f, "link failed: {e}"),
        }
    }
}

impl<E: core::error::Error + 'static> core::error::Error for RsuError<E> {
    fn source(&self) -> Option<&(dyn core::error::Error + 'static)> {
        match self {
            RsuError::Link(e) => Some(e),
        }
    }
}

/// The roadside unit: map `'m`, policy `P`, at most `N` controlled vehicles and `E` edges, `T` tracked
/// senders, replay state in `S`.
///
/// # Example
///
/// One period of the loop over an in-memory link, with the embedded policy: a vehicle's signed report goes
/// in, one advisory comes out, tagged with that vehicle's key, and the loop waits out the period.
///
/// ```
/// # #[cfg(feature = "embedded-model")]
/// # fn main() -> Result<(), rsu_runtime::rsu::RsuError<rsu_runtime::link::LinkFull>> {
/// use embedded_hal::delay::DelayNs;
/// use rsu_runtime::auth::KeySet;
/// use rsu_runtime::graph::{E_MAX, N_MAX};
/// use rsu_runtime::link::MemoryLink;
/// use rsu_runtime::map::{IntersectionMap, paper_paths};
/// use rsu_runtime::message::{
///     AdvisoryKind, Frame, FrameAccumulator, MAX_COBS_FRAME_LEN, Message, Powertrain, Sender, VehicleReport,
///     encode_cobs_frame,
/// };
/// use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
/// use rsu_runtime::rsu::{Clock, Rsu, RsuConfig, RsuError};
///
/// /// A clock that stands still at 1 s, and a delay that adds up what it is asked to wait.
/// struct Frozen;
/// impl Clock for Frozen {
///     fn now_ms(&mut self) -> u64 {
///         1_000
///     }
/// }
/// struct Waited(u64);
/// impl DelayNs for Waited {
///     fn delay_ns(&mut self, ns: u32) {
///         self.0 += u64::from(ns);
///     }
/// }
///
/// let map = IntersectionMap::paper();
/// let keys = KeySet::derive(b"doc example");
/// let actor = NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view());
/// let mut rsu: Rsu<'_, _, N_MAX, E_MAX, 64> = Rsu::new(&map, actor, RsuConfig::default(), &[], keys.clone());
///
/// // Vehicle 7, 30 m before its stop line on path 1, reports under its own key.
/// let ([x_m, y_m], heading_rad) = paper_paths()[1].pose_at(70.0);
/// let report = VehicleReport {
///     vehicle_id: 7,
///     timestamp_ms: 1_000,
///     path: 1,
///     position_m: 70.0,
///     x_m,
///     y_m,
///     heading_rad,
///     speed_mps: 10.0,
///     accel_mps2: 0.0,
///     powertrain: Powertrain::Petrol,
/// };
/// let key = keys.vehicle_key(7);
/// let frame = Frame::new(Sender::Vehicle(7), 1, Message::Report(report));
/// let mut buf = [0u8; MAX_COBS_FRAME_LEN];
/// let wire = encode_cobs_frame(&frame, Some(&key), &mut buf).expect("MAX_COBS_FRAME_LEN holds every frame");
/// let mut link = MemoryLink::<1024, 1024>::new();
/// link.receive(wire).map_err(RsuError::Link)?;
///
/// let mut delay = Waited(0);
/// rsu.run(&mut link, &mut delay, &mut Frozen, Some(1))?;
/// assert_eq!((rsu.stats().ticks, rsu.stats().reports, rsu.stats().advised), (1, 1, 1));
/// assert_eq!(delay.0, 100_000_000); // the rest of the 100 ms period, in ns
///
/// let mut received = Vec::new();
/// FrameAccumulator::<MAX_COBS_FRAME_LEN>::new()
///     .feed(link.sent(), |frame| received.push(frame.map(|d| (d.frame.message, d.verify(&key)))));
/// let [Ok((Message::Advisory(advisory), true))] = received[..] else {
///     panic!("one advisory, tagged with vehicle 7's key: {received:?}")
/// };
/// assert_eq!(advisory.vehicle_id, 7);
/// let AdvisoryKind::Accelerate { accel_mps2, valid_for_ms } = advisory.kind else { panic!("{advisory:?}") };
/// assert!((EMBEDDED_WEIGHTS.a_min..=EMBEDDED_WEIGHTS.a_max).contains(&accel_mps2));
/// assert_eq!(valid_for_ms, RsuConfig::default().advisory_valid_ms);
/// # Ok(())
/// # }
/// # #[cfg(not(feature = "embedded-model"))]
/// # fn main() {}
/// ```
pub struct Rsu<'m, P, const N: usize, const E: usize, const T: usize, S = Volatile> {
    map: &'m IntersectionMap,
    /// Half-width of the square that holds the map's paths, plus [`MAP_MARGIN_M`].
    extent_m: f32,
    policy: P,
    shield: Shield<N>,
    liveness: Liveness<N>,
    graph: Graph<N, E>,
    config: RsuConfig,
    keys: KeySet,
    omega: f32,
    policies: Vec<f32, MAX_POLICIES>,
    peers: Vec<Peer, T>,
    /// Highest operator sequence number accepted (0: none yet; numbers start at 1, as vehicles' do).
    operator_sequence: u64,
    /// Sequence number of the next advisory.
    sequence: u64,
    /// Advisory numbers below this are covered by the stored state.
    reserved: u64,
    store: S,
    accumulator: FrameAccumulator<MAX_COBS_FRAME_LEN>,
    stats: RsuStats,
}

impl<'m, P: Policy<N, E>, const N: usize, const E: usize, const T: usize> Rsu<'m, P, N, E, T> {
    /// An RSU for `map` running `policy` whose replay state lives only in memory ([`Volatile`]: for
    /// simulation and tests); `policies` are the ω presets operators may select by index; `keys`
    /// authenticate vehicles and the operator (configuration, never compiled in).
    pub fn new(map: &'m IntersectionMap, policy: P, config: RsuConfig, policies: &[f32], keys: KeySet) -> Self {
        match Self::with_store(map, policy, config, policies, keys, Volatile) {
            Ok(rsu) => rsu,
            Err(never) => match never {},
        }
    }
}

impl<'m, P: Policy<N, E>, const N: usize, const E: usize, const T: usize, S: StateStore> Rsu<'m, P, N, E, T, S> {
    /// [`Rsu::new`] with its replay state in `store`: continues the operator's and the advisories'
    /// sequences where the last run left them, and reserves the first block of advisory numbers. Fails
    /// if the store cannot be read or written: an RSU that cannot keep replay state must not start.
    pub fn with_store(
        map: &'m IntersectionMap,
        policy: P,
        config: RsuConfig,
        policies: &[f32],
        keys: KeySet,
        mut store: S,
    ) -> Result<Self, S::Error> {
        let state = store.load()?;
        let sequence = state.advisory_sequence.max(1);
        let reserved = sequence.saturating_add(ADVISORY_BLOCK);
        store.store(&PersistentState { operator_sequence: state.operator_sequence, advisory_sequence: reserved })?;
        let (a_min, a_max) = policy.bounds();
        let shield = ShieldConfig::new(map.speed_limit_mps(), a_min, a_max);
        let mut presets = Vec::new();
        for &w in policies.iter().filter(|w| (0.0..=1.0).contains(*w)).take(MAX_POLICIES) {
            let _ = presets.push(w);
        }
        let omega = if (0.0..=1.0).contains(&config.omega) { config.omega } else { 0.5 };
        let longest = (0..map.path_count()).filter_map(|p| map.path(p as u8)).map(|p| p.length_m).fold(0.0, f32::max);
        Ok(Self {
            map,
            extent_m: longest + MAP_MARGIN_M,
            policy,
            shield: Shield::new(shield),
            liveness: Liveness::new(config.liveness, shield),
            graph: Graph::new(),
            config,
            keys,
            omega,
            policies: presets,
            peers: Vec::new(),
            operator_sequence: state.operator_sequence,
            sequence,
            reserved,
            store,
            accumulator: FrameAccumulator::new(),
            stats: RsuStats::default(),
        })
    }

    /// The replay state as it stands (what the store holds, or will after the next reservation).
    pub fn persistent_state(&self) -> PersistentState {
        PersistentState { operator_sequence: self.operator_sequence, advisory_sequence: self.reserved }
    }

    /// Counters.
    pub fn stats(&self) -> RsuStats {
        self.stats
    }

    /// The liveness watcher (its counters in detail, who is in the fallback).
    pub fn liveness(&self) -> &Liveness<N> {
        &self.liveness
    }

    /// The ω in force.
    pub fn omega(&self) -> f32 {
        self.omega
    }

    /// The graph of the last tick.
    pub fn graph(&self) -> &Graph<N, E> {
        &self.graph
    }

    /// Vehicles with a live track (reported within `stale_after_ms` as of the last check).
    pub fn tracked(&self) -> usize {
        self.peers.iter().filter(|p| p.track.is_some()).count()
    }

    /// Handles one decoded frame (or decode error) received at `now_ms`: authenticates it and applies it,
    /// or refuses it with a counted [`Rejection`].
    pub fn accept(&mut self, frame: Result<Decoded<'_>, DecodeError>, now_ms: u64) -> Result<(), Rejection> {
        let result = self.apply(frame, now_ms);
        if let Err(rejection) = result {
            self.count(rejection);
        }
        result
    }

    fn count(&mut self, rejection: Rejection) {
        let s = &mut self.stats;
        let counter = match rejection {
            Rejection::Decode(e) => {
                match e {
                    DecodeError::Version { .. } => s.rejected_version += 1,
                    DecodeError::InvalidField(_) => s.rejected_invalid_field += 1,
                    DecodeError::Malformed | DecodeError::Framing | DecodeError::TooLong => {}
                }
                &mut s.rejected_frames
            }
            Rejection::Echo => &mut s.rejected_frames,
            Rejection::Unauthenticated => &mut s.rejected_unauthenticated,
            Rejection::Tampered => &mut s.rejected_tampered,
            Rejection::WrongKey => &mut s.rejected_wrong_key,
            Rejection::Replayed => &mut s.rejected_replayed,
            Rejection::NotFresh => &mut s.rejected_not_fresh,
            Rejection::TableFull => &mut s.rejected_table_full,
            Rejection::UnknownPath => &mut s.rejected_unknown_path,
            Rejection::Implausible(_) => &mut s.rejected_implausible,
            Rejection::TimeBackwards => &mut s.rejected_time_backwards,
            Rejection::Jump => &mut s.rejected_jump,
            Rejection::UnknownPolicy => &mut s.rejected_operator,
            Rejection::NotPersisted => &mut s.rejected_unpersisted,
        };
        *counter += 1;
    }

    fn apply(&mut self, frame: Result<Decoded<'_>, DecodeError>, now_ms: u64) -> Result<(), Rejection> {
        let decoded = frame.map_err(Rejection::Decode)?;
        let Frame { sender, sequence, message, .. } = decoded.frame;
        if let Message::Advisory(_) = message {
            return Err(Rejection::Echo);
        }
        if decoded.is_untagged() {
            return Err(Rejection::Unauthenticated);
        }
        match (sender, message) {
            (Sender::Operator, Message::Operator(command)) => {
                if !decoded.verify(self.keys.operator_key()) {
                    return Err(Rejection::Tampered);
                }
                if sequence <= self.operator_sequence {
                    return Err(Rejection::Replayed);
                }
                // Stored before applied: a restart in between leaves the command unapplied, never replayable.
                let state = PersistentState { operator_sequence: sequence, advisory_sequence: self.reserved };
                self.store.store(&state).map_err(|_| Rejection::NotPersisted)?;
                self.operator_sequence = sequence;
                self.apply_command(command)
            }
            (Sender::Vehicle(id), message) => {
                if !decoded.verify(&self.keys.vehicle_key(id)) {
                    return Err(Rejection::Tampered);
                }
                match message {
                    Message::Report(report) if report.vehicle_id == id => self.accept_report(sequence, report, now_ms),
                    _ => Err(Rejection::WrongKey),
                }
            }
            (Sender::Operator, _) => {
                if !decoded.verify(self.keys.operator_key()) {
                    return Err(Rejection::Tampered);
                }
                Err(Rejection::WrongKey)
            }
            // RSUs send advisories only, and those were refused above.
            (Sender::Rsu, _) => Err(Rejection::WrongKey),
        }
    }

    fn apply_command(&mut self, command: OperatorCommand) -> Result<(), Rejection> {
        match command {
            OperatorCommand::SetOmega(omega) => self.omega = omega, // validated by the decoder
            OperatorCommand::SelectPolicy(index) => match self.policies.get(index as usize) {
                Some(&omega) => self.omega = omega,
                None => return Err(Rejection::UnknownPolicy),
            },
        }
        self.stats.operator_commands += 1;
        Ok(())
    }

    fn accept_report(&mut self, sequence: u64, report: VehicleReport, now_ms: u64) -> Result<(), Rejection> {
        // Freshness first: a frame outside the window must take no table slot and move no sequence.
        let config = self.config;
        if report.timestamp_ms.saturating_add(config.max_report_age_ms) < now_ms
            || report.timestamp_ms > now_ms.saturating_add(config.max_clock_skew_ms)
        {
            return Err(Rejection::NotFresh);
        }
        let slot = match self.peers.iter().position(|p| p.id == report.vehicle_id) {
            Some(slot) => slot,
            None => {
                if self.peers.is_full() {
                    self.expire(now_ms);
                }
                let peer = Peer { id: report.vehicle_id, sequence: 0, last_ms: now_ms, track: None };
                self.peers.push(peer).map_err(|_| Rejection::TableFull)?;
                self.peers.len() - 1
            }
        };
        let Some(peer) = self.peers.get_mut(slot) else { return Err(Rejection::TableFull) };
        // Sequence numbers start at 1: 0 is never above the "nothing seen" state of a new peer.
        if sequence <= peer.sequence {
            return Err(Rejection::Replayed);
        }
        // The frame is authentic and fresh: its sequence number is spent whatever the checks below say.
        peer.sequence = sequence;
        peer.last_ms = now_ms;

        let Some(path) = self.map.path(report.path) else { return Err(Rejection::UnknownPath) };
        if !(-PATH_MARGIN_M..=path.length_m + PATH_MARGIN_M).contains(&report.position_m) {
            return Err(Rejection::Implausible(Field::Position));
        }
        if report.x_m.abs() > self.extent_m || report.y_m.abs() > self.extent_m {
            return Err(Rejection::Implausible(Field::Coordinates));
        }
        if let Some(track) = &peer.track {
            let last = &track.report;
            if report.timestamp_ms < last.timestamp_ms {
                return Err(Rejection::TimeBackwards);
            }
            let dt_s = (report.timestamp_ms - last.timestamp_ms) as f32 / 1000.0;
            let moved_m = libm::hypotf(report.x_m - last.x_m, report.y_m - last.y_m);
            // A NaN distance (impossible after validation) would also be refused: it is not within reach.
            let within_reach = moved_m <= config.max_speed_mps * dt_s + config.jump_margin_m;
            if !within_reach {
                return Err(Rejection::Jump);
            }
            if track.received_ms == now_ms {
                self.stats.superseded += 1;
            }
        }
        peer.track = Some(Track { report, received_ms: now_ms });
        self.stats.reports += 1;
        Ok(())
    }

    /// Drops the tracks of silent vehicles, and forgets vehicles silent for longer than a replay could
    /// still be fresh.
    fn expire(&mut self, now_ms: u64) {
        let stale_after = self.config.stale_after_ms;
        let remember = stale_after.max(self.config.max_report_age_ms.saturating_add(self.config.max_clock_skew_ms));
        for peer in self.peers.iter_mut() {
            if peer.track.is_some_and(|t| now_ms.saturating_sub(t.received_ms) > stale_after) {
                peer.track = None;
                self.stats.stale_dropped += 1;
            }
        }
        self.peers.retain(|p| p.track.is_some() || now_ms.saturating_sub(p.last_ms) <= remember);
    }

    /// One decision step at `now_ms`: read what the link has, decide, write advisories, each tagged with
    /// the addressed vehicle's key.
    pub fn tick<L: Read + ReadReady + Write>(
        &mut self,
        link: &mut L,
        now_ms: u64,
    ) -> Result<TickSummary, RsuError<L::Error>> {
        self.stats.ticks += 1;
        let mut buf = [0u8; 256];
        let mut budget = self.config.max_read_per_tick;
        while budget > 0 && link.read_ready().map_err(RsuError::Link)? {
            let want = buf.len().min(budget);
            let n = link.read(&mut buf[..want]).map_err(RsuError::Link)?;
            if n == 0 {
                break;
            }
            budget -= n;
            let mut accumulator = core::mem::take(&mut self.accumulator);
            accumulator.feed(&buf[..n], |m| {
                let _ = self.accept(m, now_ms); // counted in the stats
            });
            self.accumulator = accumulator;
        }
        // A tick sends at most one advisory per tracked sender (N controlled, the rest told to plan locally).
        let most = (N + T) as u64;
        if self.sequence.saturating_add(most) > self.reserved {
            let reserved = self.sequence.saturating_add(most).saturating_add(ADVISORY_BLOCK);
            let state = PersistentState { operator_sequence: self.operator_sequence, advisory_sequence: reserved };
            match self.store.store(&state) {
                Ok(()) => self.reserved = reserved,
                Err(_) => self.stats.state_store_failures += 1,
            }
        }
        // `decide` borrows the RSU; the emitter gets its own copy of the keys and the sequence counter.
        let keys = self.keys.clone();
        let mut sequence = self.sequence;
        let summary = self.decide(now_ms, |advisory| {
            let mut frame = [0u8; MAX_COBS_FRAME_LEN];
            let key = keys.vehicle_key(advisory.vehicle_id);
            let signed = Frame::new(Sender::Rsu, sequence, Message::Advisory(*advisory));
            sequence += 1;
            match encode_cobs_frame(&signed, Some(&key), &mut frame) {
                Ok(bytes) => link.write_all(bytes).map_err(RsuError::Link),
                Err(_) => Ok(()), // MAX_COBS_FRAME_LEN always fits a frame
            }
        });
        self.sequence = sequence;
        summary
    }

    /// Decides for the tracked vehicles and hands each advisory to `emit`: [`Rsu::observe`], then
    /// [`Rsu::act`].
    pub fn decide<X>(
        &mut self,
        now_ms: u64,
        mut emit: impl FnMut(&Advisory) -> Result<(), X>,
    ) -> Result<TickSummary, X> {
        let observed = self.observe(now_ms, &mut emit)?;
        let acted = self.act(now_ms, &mut emit)?;
        Ok(TickSummary {
            controlled: acted.controlled,
            advised: observed.advised + acted.advised,
            local_planning: observed.local_planning + acted.local_planning,
        })
    }

    /// First half of a decision: drops silent vehicles, keeps the `N` nearest the junction and builds the
    /// graph of them ([`Rsu::graph`]); vehicles beyond capacity (or all, if the graph cannot be built) are
    /// told to plan locally through `emit`. A learner observes the graph between this and [`Rsu::act`].
    pub fn observe<X>(
        &mut self,
        now_ms: u64,
        mut emit: impl FnMut(&Advisory) -> Result<(), X>,
    ) -> Result<TickSummary, X> {
        self.expire(now_ms);
        let mut all: Vec<Vehicle, T> = Vec::new();
        for track in self.peers.iter().filter_map(|p| p.track.as_ref()) {
            let _ = all.push(Vehicle::from_report(&track.report));
        }
        let mut kept: Vec<Vehicle, N> = Vec::new();
        let mut dropped: Vec<u32, T> = Vec::new();
        select_nearest(self.map, &all, &mut kept, &mut dropped);
        let mut summary = TickSummary::default();
        for &id in &dropped {
            self.stats.over_capacity += 1;
            let kind = AdvisoryKind::UseLocalPlanning(LocalPlanningReason::OverCapacity);
            self.send(now_ms, id, kind, &mut summary, &mut emit)?;
        }
        // Duplicates cannot occur (the table is keyed by id), paths are checked on arrival and ω is
        // validated; should the build still fail, refuse every vehicle rather than guess.
        if let Err(GraphError::TooManyVehicles | GraphError::DuplicateVehicle { .. } | GraphError::Omega)
        | Err(GraphError::UnknownPath { .. }) = self.graph.build(self.map, &kept, self.omega)
        {
            for v in &kept {
                let kind = AdvisoryKind::UseLocalPlanning(LocalPlanningReason::InvalidReport);
                self.send(now_ms, v.id, kind, &mut summary, &mut emit)?;
            }
        }
        summary.controlled = self.graph.nodes().len();
        Ok(summary)
    }

    /// Second half of a decision: infers on the graph [`Rsu::observe`] built, lets the liveness fallback
    /// rewrite the proposals of the vehicles it has taken over, shields, and hands one advisory per graph
    /// vehicle to `emit`.
    pub fn act<X>(&mut self, now_ms: u64, mut emit: impl FnMut(&Advisory) -> Result<(), X>) -> Result<TickSummary, X> {
        let mut summary = TickSummary { controlled: self.graph.nodes().len(), ..TickSummary::default() };
        let mut proposed = [f32::NAN; N];
        if self.policy.infer(&self.graph, &mut proposed).is_err() {
            proposed = [f32::NAN; N];
        }
        // The fallback rewrites the proposals of the vehicles it has taken over; the shield filters them all.
        self.liveness.apply(self.map, &self.graph, now_ms, &mut proposed);
        let live = self.liveness.stats();
        self.stats.liveness_entries = live.entries;
        self.stats.liveness_junction_stalls = live.junction_stalls;
        self.stats.liveness_vehicle_steps = live.vehicle_steps;
        self.stats.liveness_concerned_steps = live.concerned_steps;
        let mut verdicts = [Verdict::LocalPlanning(LocalPlanningReason::OverCapacity); N];
        if self.config.shield {
            self.shield.check(self.map, &self.graph, &proposed, &mut verdicts);
            self.stats.substituted += self.shield.substituted() as u64;
            self.stats.deferred += self.shield.deferred() as u64;
            self.stats.held_in_junction += self.shield.held_in_junction() as u64;
        } else {
            self.shield.clamp_only(&self.graph, &proposed, &mut verdicts);
        }
        let valid_for_ms = self.config.advisory_valid_ms;
        for (slot, verdict) in verdicts.iter().enumerate().take(self.graph.nodes().len()) {
            let kind = match *verdict {
                Verdict::Advise(accel_mps2) => AdvisoryKind::Accelerate { accel_mps2, valid_for_ms },
                Verdict::LocalPlanning(reason) => AdvisoryKind::UseLocalPlanning(reason),
            };
            // `send` needs `&mut self`, so the id is read out of the graph first.
            let id = self.graph.nodes()[slot].vehicle.id;
            self.send(now_ms, id, kind, &mut summary, &mut emit)?;
        }
        Ok(summary)
    }

    fn send<X>(
        &mut self,
        now_ms: u64,
        vehicle_id: u32,
        kind: AdvisoryKind,
        summary: &mut TickSummary,
        emit: &mut impl FnMut(&Advisory) -> Result<(), X>,
    ) -> Result<(), X> {
        match kind {
            AdvisoryKind::Accelerate { .. } => {
                summary.advised += 1;
                self.stats.advised += 1;
            }
            AdvisoryKind::UseLocalPlanning(_) => {
                summary.local_planning += 1;
                self.stats.local_planning += 1;
            }
        }
        emit(&Advisory { vehicle_id, timestamp_ms: now_ms, kind })
    }

    /// Runs `ticks` ticks (forever with `None`), one per period.
    pub fn run<L, D, C>(
        &mut self,
        link: &mut L,
        delay: &mut D,
        clock: &mut C,
        ticks: Option<u64>,
    ) -> Result<(), RsuError<L::Error>>
    where
        L: Read + ReadReady + Write,
        D: DelayNs,
        C: Clock,
    {
        let period = self.config.period_ms as u64;
        let mut deadline = clock.now_ms();
        let mut done = 0;
        while ticks.is_none_or(|t| done < t) {
            let now = clock.now_ms();
            self.tick(link, now)?;
            done += 1;
            // Fixed-rate schedule; after an overrun, restart from now instead of bursting to catch up.
            deadline = (deadline + period).max(now);
            let after = clock.now_ms();
            if deadline > after {
                delay.delay_ms((deadline - after) as u32);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use std::boxed::Box;

    use super::*;
    use crate::auth::Key;
    use crate::map::paper_paths;
    use crate::message::{MAX_FRAME_LEN, Powertrain};

    #[test]
    fn rejections_and_tick_errors_are_errors_that_name_their_cause() {
        use core::error::Error as _;
        use std::string::ToString;
        let decode = Rejection::Decode(DecodeError::Framing);
        let boxed: Box<dyn core::error::Error> = Box::new(decode);
        assert_eq!(boxed.to_string(), "broken COBS framing");
        assert_eq!(decode.source().map(|e| e.to_string()).as_deref(), Some("broken COBS framing"));
        assert_eq!(Rejection::Replayed.source().map(|e| e.to_string()), None);
        assert!(Rejection::Implausible(Field::Position).to_string().contains("Position"));
        let link = RsuError::Link(crate::link::LinkFull);
        assert!(link.to_string().starts_with("link failed: "), "{link}");
        assert!(link.source().is_some());
    }

    /// A policy that proposes a constant, to test the loop without weights.
    struct Constant(f32);
    impl<const N: usize, const E: usize> Policy<N, E> for Constant {
        type Error = ();
        fn infer(&mut self, g: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), ()> {
            *out = [0.0; N];
            out[..g.nodes().len()].iter_mut().for_each(|a| *a = self.0);
            Ok(())
        }
        fn bounds(&self) -> (f32, f32) {
            (-5.0, 5.0)
        }
    }

    /// An in-memory link of `B` bytes each way.
    struct Link<const B: usize> {
        rx: heapless::Deque<u8, B>,
        tx: heapless::Vec<u8, B>,
    }
    impl<const B: usize> Link<B> {
        fn new() -> Box<Self> {
            Box::new(Self { rx: heapless::Deque::new(), tx: heapless::Vec::new() })
        }
        fn push(&mut self, bytes: &[u8]) {
            for &b in bytes {
                self.rx.push_back(b).unwrap();
            }
        }
    }
    impl<const B: usize> embedded_io::ErrorType for Link<B> {
        type Error = core::convert::Infallible;
    }
    impl<const B: usize> Read for Link<B> {
        fn read(&mut self, buf: &mut [u8]) -> Result<usize, Self::Error> {
            let mut n = 0;
            while n < buf.len() {
                match self.rx.pop_front() {
                    Some(b) => buf[n] = b,
                    None => break,
                }
                n += 1;
            }
            Ok(n)
        }
    }
    impl<const B: usize> ReadReady for Link<B> {
        fn read_ready(&mut self) -> Result<bool, Self::Error> {
            Ok(!self.rx.is_empty())
        }
    }
    impl<const B: usize> Write for Link<B> {
        fn write(&mut self, buf: &[u8]) -> Result<usize, Self::Error> {
            let n = buf.len().min(self.tx.capacity() - self.tx.len());
            let _ = self.tx.extend_from_slice(&buf[..n]);
            Ok(n)
        }
        fn flush(&mut self) -> Result<(), Self::Error> {
            Ok(())
        }
    }
    type SmallLink = Link<8192>;

    /// The senders' side: the same key derivation as the RSU's, one sequence counter (so every sender's
    /// numbers increase).
    struct Senders {
        keys: KeySet,
        sequence: u64,
    }

    impl Senders {
        fn new() -> Self {
            Self { keys: KeySet::derive(b"rsu unit tests"), sequence: 0 }
        }

        fn rsu<'m, P: Policy<N, E>, const N: usize, const E: usize, const T: usize>(
            &self,
            map: &'m IntersectionMap,
            policy: P,
            config: RsuConfig,
            presets: &[f32],
        ) -> Box<Rsu<'m, P, N, E, T>> {
            Box::new(Rsu::new(map, policy, config, presets, self.keys.clone()))
        }

        /// A frame from `sender` under `key`, with the next sequence number.
        fn frame(
            &mut self,
            sender: Sender,
            message: Message,
            key: Option<&Key>,
        ) -> heapless::Vec<u8, MAX_COBS_FRAME_LEN> {
            self.sequence += 1;
            self.frame_at(self.sequence, sender, message, key)
        }

        fn frame_at(
            &self,
            sequence: u64,
            sender: Sender,
            message: Message,
            key: Option<&Key>,
        ) -> heapless::Vec<u8, MAX_COBS_FRAME_LEN> {
            let mut buf = [0u8; MAX_COBS_FRAME_LEN];
            let bytes = encode_cobs_frame(&Frame::new(sender, sequence, message), key, &mut buf).unwrap();
            heapless::Vec::from_slice(bytes).unwrap()
        }

        /// `report`, authenticated by its vehicle.
        fn report(&mut self, report: VehicleReport) -> heapless::Vec<u8, MAX_COBS_FRAME_LEN> {
            let key = self.keys.vehicle_key(report.vehicle_id);
            self.frame(Sender::Vehicle(report.vehicle_id), Message::Report(report), Some(&key))
        }

        /// `command`, authenticated by the operator.
        fn command(&mut self, command: OperatorCommand) -> heapless::Vec<u8, MAX_COBS_FRAME_LEN> {
            let key = self.keys.operator_key().clone();
            self.frame(Sender::Operator, Message::Operator(command), Some(&key))
        }
    }

    /// Vehicle `id` at `s` along `path` of the paper map, at its true pose, stamped `t_ms`.
    fn report_at(id: u32, path: u8, s: f32, t_ms: u64) -> VehicleReport {
        let ([x_m, y_m], heading_rad) = paper_paths()[path as usize].pose_at(s);
        VehicleReport {
            vehicle_id: id,
            timestamp_ms: t_ms,
            path,
            position_m: s,
            x_m,
            y_m,
            heading_rad,
            speed_mps: 5.0,
            accel_mps2: 0.0,
            powertrain: Powertrain::Petrol,
        }
    }

    fn report(id: u32, path: u8, s: f32) -> VehicleReport {
        report_at(id, path, s, 1000)
    }

    /// Decodes what the RSU wrote, checking every advisory's tag under its vehicle's key.
    fn advisories<const B: usize>(link: &mut Link<B>, keys: &KeySet) -> std::vec::Vec<Advisory> {
        let mut out = std::vec::Vec::new();
        let mut acc = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
        acc.feed(&link.tx, |m| {
            let d = m.unwrap();
            let Message::Advisory(a) = d.frame.message else { panic!("not an advisory") };
            assert_eq!(d.frame.sender, Sender::Rsu);
            assert!(d.verify(&keys.vehicle_key(a.vehicle_id)));
            out.push(a);
        });
        link.tx.clear();
        out
    }

    fn paper() -> IntersectionMap {
        IntersectionMap::paper()
    }

    #[test]
    fn tick_answers_every_reporting_vehicle() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(1.0), RsuConfig::default(), &[0.1, 0.9]);
        let mut link = SmallLink::new();
        for id in 0..6 {
            link.push(&tx.report(report(id, (id % 12) as u8, 10.0 + 10.0 * id as f32)));
        }
        link.push(&tx.report(VehicleReport { path: 200, ..report(99, 0, 10.0) })); // unknown path
        link.push(&[0x42, 0x00]); // garbage frame
        link.push(&tx.command(OperatorCommand::SelectPolicy(1)));
        let summary = rsu.tick(&mut *link, 1000).unwrap();
        assert_eq!(summary, TickSummary { controlled: 4, advised: 4, local_planning: 2 });
        let out = advisories(&mut link, &tx.keys);
        assert_eq!(out.len(), 6);
        // The two farthest (ids 0 and 1, at s = 10 and 20) are over capacity.
        for a in &out {
            match a.kind {
                AdvisoryKind::UseLocalPlanning(LocalPlanningReason::OverCapacity) => assert!(a.vehicle_id < 2),
                AdvisoryKind::Accelerate { accel_mps2, .. } => assert_eq!(accel_mps2, 1.0),
                other => panic!("unexpected {other:?}"),
            }
        }
        let stats = rsu.stats();
        assert_eq!((stats.rejected_unknown_path, stats.rejected_frames, stats.operator_commands), (1, 1, 1));
        assert_eq!((stats.over_capacity, stats.reports), (2, 6));
        assert_eq!(rsu.omega(), 0.9);
    }

    #[test]
    fn shield_off_only_clamps() {
        let map = paper();
        // Two vehicles 1 m apart on one path: the shield rejects both, clamping alone does not.
        for (shield, advised) in [(true, 0), (false, 2)] {
            let mut tx = Senders::new();
            let config = RsuConfig { shield, ..RsuConfig::default() };
            let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(9.0), config, &[]);
            let mut link = SmallLink::new();
            link.push(&tx.report(report(1, 1, 50.0)));
            link.push(&tx.report(report(2, 1, 51.0)));
            assert_eq!(rsu.tick(&mut *link, 1000).unwrap().advised, advised);
            for a in advisories(&mut link, &tx.keys) {
                if let AdvisoryKind::Accelerate { accel_mps2, .. } = a.kind {
                    assert_eq!(accel_mps2, 5.0);
                }
            }
        }
    }

    #[test]
    fn silent_vehicles_are_dropped_and_the_empty_scene_is_served() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let mut link = SmallLink::new();
        // An empty scene: nothing to advise, nothing refused.
        assert_eq!(rsu.tick(&mut *link, 0).unwrap(), TickSummary::default());
        link.push(&tx.report(report_at(1, 1, 50.0, 0)));
        assert_eq!(rsu.tick(&mut *link, 0).unwrap().controlled, 1);
        assert_eq!(rsu.tick(&mut *link, 400).unwrap().controlled, 1);
        assert_eq!(rsu.tick(&mut *link, 600).unwrap().controlled, 0);
        assert_eq!(rsu.stats().stale_dropped, 1);
        assert_eq!(rsu.tracked(), 0);
        link.push(&tx.command(OperatorCommand::SelectPolicy(3)));
        rsu.tick(&mut *link, 700).unwrap();
        assert_eq!(rsu.stats().rejected_operator, 1);
        // After silence the vehicle is picked up afresh, wherever it now is.
        link.push(&tx.report(report_at(1, 1, 90.0, 800)));
        assert_eq!(rsu.tick(&mut *link, 800).unwrap().controlled, 1);
        assert_eq!(rsu.stats().rejected_jump, 0);
    }

    /// Feeds each frame to a fresh RSU that also holds one good vehicle, and checks the frame's typed
    /// rejection and that the good vehicle is still served.
    #[test]
    fn garbage_truncated_and_invalid_frames_are_typed_and_counted() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let good = tx.report(report(1, 1, 50.0));
        assert_eq!(rsu.accept(decode_cobs_frame_copy(&good).as_result(), 1000), Ok(()));

        let whole = tx.report(report(2, 2, 50.0));
        let mut raw = [0u8; MAX_FRAME_LEN];
        let n = unstuff(&whole, &mut raw);
        // Every truncation: typed errors or a failed tag, never a panic or an acceptance.
        for cut in 0..n {
            let r = rsu.accept(crate::message::decode_frame(&raw[..cut]), 1000);
            assert!(matches!(r, Err(Rejection::Decode(_)) | Err(Rejection::Tampered)), "cut {cut}: {r:?}");
        }
        assert_eq!(
            rsu.accept(crate::message::decode_frame(&[0x13, 0x37]), 1000),
            Err(Rejection::Decode(DecodeError::Version { found: 0x13 }))
        );
        let mut broken = [0x05, 0x01, 0x00];
        assert_eq!(
            rsu.accept(crate::message::decode_cobs_frame(&mut broken), 1000),
            Err(Rejection::Decode(DecodeError::Framing))
        );
        let invalid = [
            (VehicleReport { speed_mps: f32::NAN, ..report(3, 1, 40.0) }, Field::Speed),
            (VehicleReport { speed_mps: -2.0, ..report(3, 1, 40.0) }, Field::Speed),
            (VehicleReport { speed_mps: 80.0, ..report(3, 1, 40.0) }, Field::Speed),
            (VehicleReport { accel_mps2: 40.0, ..report(3, 1, 40.0) }, Field::Acceleration),
            (VehicleReport { x_m: f32::INFINITY, ..report(3, 1, 40.0) }, Field::Coordinates),
            (VehicleReport { heading_rad: f32::NAN, ..report(3, 1, 40.0) }, Field::Heading),
            (VehicleReport { position_m: f32::NEG_INFINITY, ..report(3, 1, 40.0) }, Field::Position),
        ];
        for (r, field) in invalid {
            let frame = tx.report(r);
            assert_eq!(
                rsu.accept(decode_cobs_frame_copy(&frame).as_result(), 1000),
                Err(Rejection::Decode(DecodeError::InvalidField(field)))
            );
        }
        let stats = rsu.stats();
        assert_eq!(stats.rejected_invalid_field, 7);
        assert_eq!(stats.rejected_version, 1);
        assert_eq!(stats.reports, 1);
        let mut sink = SmallLink::new();
        assert_eq!(rsu.tick(&mut *sink, 1000).unwrap().controlled, 1);
    }

    #[test]
    fn wrong_version_is_counted() {
        let map = paper();
        let tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let key = tx.keys.vehicle_key(1);
        let frame = Frame { version: 3, ..Frame::new(Sender::Vehicle(1), 1, Message::Report(report(1, 1, 50.0))) };
        let mut buf = [0u8; MAX_COBS_FRAME_LEN];
        let mut bytes = heapless::Vec::<u8, MAX_COBS_FRAME_LEN>::from_slice(
            encode_cobs_frame(&frame, Some(&key), &mut buf).unwrap(),
        )
        .unwrap();
        let r = rsu.accept(crate::message::decode_cobs_frame(&mut bytes), 1000);
        assert_eq!(r, Err(Rejection::Decode(DecodeError::Version { found: 3 })));
        assert_eq!((rsu.stats().rejected_version, rsu.stats().rejected_frames), (1, 1));
    }

    #[test]
    fn implausible_reports_are_refused_and_counted() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let length = map.path(1).unwrap().length_m;
        let cases = [
            (VehicleReport { path: 12, ..report(5, 1, 40.0) }, Rejection::UnknownPath),
            (VehicleReport { path: 255, ..report(5, 1, 40.0) }, Rejection::UnknownPath),
            (VehicleReport { position_m: -20.0, ..report(5, 1, 40.0) }, Rejection::Implausible(Field::Position)),
            (
                VehicleReport { position_m: length + 20.0, ..report(5, 1, 40.0) },
                Rejection::Implausible(Field::Position),
            ),
            (VehicleReport { x_m: 4000.0, ..report(5, 1, 40.0) }, Rejection::Implausible(Field::Coordinates)),
            (VehicleReport { y_m: -900.0, ..report(5, 1, 40.0) }, Rejection::Implausible(Field::Coordinates)),
            (report_at(5, 1, 40.0, 1201), Rejection::NotFresh),
            (report_at(5, 1, 40.0, 5000), Rejection::NotFresh),
        ];
        for (r, expected) in cases {
            let frame = tx.report(r);
            assert_eq!(rsu.accept(decode_cobs_frame_copy(&frame).as_result(), 1000), Err(expected), "{r:?}");
        }
        // Stamped 1001 ms before the RSU's clock: too old (1000 ms is the limit, and still accepted).
        let old = tx.report(report_at(5, 1, 40.0, 1000));
        assert_eq!(rsu.accept(decode_cobs_frame_copy(&old).as_result(), 2001), Err(Rejection::NotFresh));
        let edge = tx.report(report_at(5, 1, 40.0, 1001));
        assert_eq!(rsu.accept(decode_cobs_frame_copy(&edge).as_result(), 2001), Ok(()));
        let s = rsu.stats();
        assert_eq!((s.rejected_unknown_path, s.rejected_implausible, s.rejected_not_fresh, s.reports), (2, 4, 3, 1));
    }

    #[test]
    fn timestamps_going_back_and_position_jumps_are_refused() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let mut link = SmallLink::new();
        link.push(&tx.report(report_at(1, 1, 40.0, 1000)));
        link.push(&tx.report(report_at(2, 4, 40.0, 1000)));
        rsu.tick(&mut *link, 1000).unwrap();
        // Vehicle 1: a report stamped earlier than its last (with a fresh sequence number).
        link.push(&tx.report(report_at(1, 1, 41.0, 900)));
        // Vehicle 2: 100 m in 100 ms (the bound is 50 m/s · 0.1 s + 5 m = 10 m), then a plausible 1.5 m.
        link.push(&tx.report(report_at(2, 4, 140.0, 1100)));
        link.push(&tx.report(report_at(2, 4, 41.5, 1100)));
        rsu.tick(&mut *link, 1100).unwrap();
        let s = rsu.stats();
        assert_eq!((s.rejected_time_backwards, s.rejected_jump, s.reports), (1, 1, 3));
        let nodes = rsu.graph().nodes();
        assert_eq!(nodes.len(), 2);
        assert_eq!(nodes[0].vehicle.s_m, 40.0, "vehicle 1 keeps its last good report");
        assert_eq!(nodes[1].vehicle.s_m, 41.5);
    }

    #[test]
    fn duplicate_ids_in_one_tick_keep_the_last_report() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let mut link = SmallLink::new();
        for s in [40.0, 41.0, 42.0] {
            link.push(&tx.report(report_at(7, 3, s, 1000)));
        }
        let summary = rsu.tick(&mut *link, 1000).unwrap();
        assert_eq!(summary.controlled, 1);
        assert_eq!(rsu.graph().nodes()[0].vehicle.s_m, 42.0);
        assert_eq!((rsu.stats().reports, rsu.stats().superseded), (3, 2));
        assert_eq!(advisories(&mut link, &tx.keys).len(), 1, "one advisory per vehicle");
    }

    #[test]
    fn unauthenticated_tampered_replayed_and_wrong_key_frames_are_counted_apart() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[0.2]);
        let check = |rsu: &mut Rsu<'_, Constant, 4, 12, 16>, frame: &[u8], expected: Result<(), Rejection>| {
            assert_eq!(rsu.accept(decode_cobs_frame_copy(frame).as_result(), 1000), expected);
        };
        let good = tx.report(report(1, 1, 50.0));
        check(&mut rsu, &good, Ok(()));
        // The same bytes again: a replay.
        check(&mut rsu, &good, Err(Rejection::Replayed));
        // An older sequence number, properly tagged: a replay too.
        let key1 = tx.keys.vehicle_key(1);
        let old = tx.frame_at(1, Sender::Vehicle(1), Message::Report(report(1, 1, 50.5)), Some(&key1));
        check(&mut rsu, &old, Err(Rejection::Replayed));
        // No tag.
        let untagged = tx.frame(Sender::Vehicle(1), Message::Report(report(1, 1, 51.0)), None);
        check(&mut rsu, &untagged, Err(Rejection::Unauthenticated));
        // A payload byte changed after tagging (the speed's lowest mantissa byte).
        let mut raw = [0u8; MAX_FRAME_LEN];
        let fresh = tx.report(report(1, 1, 51.0));
        let n = unstuff(&fresh, &mut raw);
        raw[n - TAG_LEN_FOR_TESTS - 10] ^= 0x01;
        assert_eq!(rsu.accept(crate::message::decode_frame(&raw[..n]), 1000), Err(Rejection::Tampered));
        // A vehicle's report tagged with another vehicle's key, claiming that vehicle as sender.
        let key2 = tx.keys.vehicle_key(2);
        let forged = tx.frame(Sender::Vehicle(1), Message::Report(report(1, 1, 52.0)), Some(&key2));
        check(&mut rsu, &forged, Err(Rejection::Tampered));
        // Vehicle 2, authentic, reporting about vehicle 1.
        let impersonation = tx.frame(Sender::Vehicle(2), Message::Report(report(1, 1, 52.0)), Some(&key2));
        check(&mut rsu, &impersonation, Err(Rejection::WrongKey));
        // Vehicle 2, authentic, trying to set ω: only the operator may.
        let omega = tx.frame(Sender::Vehicle(2), Message::Operator(OperatorCommand::SetOmega(1.0)), Some(&key2));
        check(&mut rsu, &omega, Err(Rejection::WrongKey));
        let select = tx.frame(Sender::Vehicle(2), Message::Operator(OperatorCommand::SelectPolicy(0)), Some(&key2));
        check(&mut rsu, &select, Err(Rejection::WrongKey));
        // Claiming to be the operator, under a vehicle key.
        let fake_operator = tx.frame(Sender::Operator, Message::Operator(OperatorCommand::SetOmega(1.0)), Some(&key2));
        check(&mut rsu, &fake_operator, Err(Rejection::Tampered));
        assert_eq!(rsu.omega(), 0.5);
        // The operator, properly: applied once, refused when replayed.
        let command = tx.command(OperatorCommand::SetOmega(0.9));
        check(&mut rsu, &command, Ok(()));
        check(&mut rsu, &command, Err(Rejection::Replayed));
        assert_eq!(rsu.omega(), 0.9);
        let select = tx.command(OperatorCommand::SelectPolicy(0));
        check(&mut rsu, &select, Ok(()));
        assert_eq!(rsu.omega(), 0.2);
        // An advisory arriving (an echo) is neither applied nor an authentication failure.
        let echo = tx.frame(
            Sender::Rsu,
            Message::Advisory(Advisory {
                vehicle_id: 1,
                timestamp_ms: 0,
                kind: AdvisoryKind::UseLocalPlanning(LocalPlanningReason::OverCapacity),
            }),
            Some(&key1),
        );
        check(&mut rsu, &echo, Err(Rejection::Echo));

        let s = rsu.stats();
        assert_eq!(s.rejected_replayed, 3);
        assert_eq!(s.rejected_unauthenticated, 1);
        assert_eq!(s.rejected_tampered, 3);
        assert_eq!(s.rejected_wrong_key, 3);
        assert_eq!(s.rejected_frames, 1);
        assert_eq!((s.reports, s.operator_commands), (1, 2));
        // Vehicle 1 is served on its one authentic report.
        let mut sink = SmallLink::new();
        assert_eq!(rsu.tick(&mut *sink, 1000).unwrap().controlled, 1);
        assert_eq!(rsu.graph().nodes()[0].vehicle.s_m, 50.0);
    }

    #[test]
    fn sequence_number_zero_is_never_accepted() {
        let map = paper();
        let tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let operator = tx.keys.operator_key().clone();
        let command =
            tx.frame_at(0, Sender::Operator, Message::Operator(OperatorCommand::SetOmega(0.1)), Some(&operator));
        let key = tx.keys.vehicle_key(1);
        let report = tx.frame_at(0, Sender::Vehicle(1), Message::Report(report(1, 1, 50.0)), Some(&key));
        for frame in [command, report] {
            assert_eq!(rsu.accept(decode_cobs_frame_copy(&frame).as_result(), 1000), Err(Rejection::Replayed));
        }
        assert_eq!(rsu.omega(), 0.5);
    }

    #[test]
    fn an_rsu_with_other_keys_accepts_nothing() {
        let map = paper();
        let mut tx = Senders::new();
        let other = KeySet::derive(b"another deployment");
        let _ = &mut tx;
        let mut rsu: Rsu<'_, _, 4, 12, 16> = Rsu::new(&map, Constant(0.0), RsuConfig::default(), &[], other);
        let mut link = SmallLink::new();
        link.push(&tx.report(report(1, 1, 50.0)));
        link.push(&tx.command(OperatorCommand::SetOmega(0.1)));
        assert_eq!(rsu.tick(&mut *link, 1000).unwrap().controlled, 0);
        assert_eq!(rsu.stats().rejected_tampered, 2);
        assert_eq!(rsu.omega(), 0.5);
    }

    #[test]
    fn replays_are_caught_after_the_sender_goes_stale() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let mut link = SmallLink::new();
        let frame = tx.report(report_at(1, 1, 50.0, 1000));
        link.push(&frame);
        rsu.tick(&mut *link, 1000).unwrap();
        // 700 ms later the track is stale, but the report is still fresh: its sequence number is remembered.
        rsu.tick(&mut *link, 1700).unwrap();
        assert_eq!(rsu.tracked(), 0);
        link.push(&frame);
        rsu.tick(&mut *link, 1700).unwrap();
        assert_eq!(rsu.stats().rejected_replayed, 1);
        // Later still, the replay is no longer fresh.
        link.push(&frame);
        rsu.tick(&mut *link, 2300).unwrap();
        assert_eq!((rsu.stats().rejected_not_fresh, rsu.stats().reports), (1, 1));
    }

    #[test]
    fn a_full_table_refuses_new_vehicles_and_counts_them() {
        let map = paper();
        let mut tx = Senders::new();
        let mut rsu = tx.rsu::<_, 4, 12, 6>(&map, Constant(0.0), RsuConfig::default(), &[]);
        let mut link = SmallLink::new();
        for id in 0..10 {
            link.push(&tx.report(report(id, (id % 12) as u8, 30.0)));
        }
        let summary = rsu.tick(&mut *link, 1000).unwrap();
        assert_eq!(summary.controlled, 4);
        let s = rsu.stats();
        assert_eq!((s.reports, s.rejected_table_full, s.over_capacity), (6, 4, 2));
        // Once the tracked vehicles have been silent past the replay window, new ones get their slots.
        link.push(&tx.report(report_at(20, 1, 30.0, 2500)));
        assert_eq!(rsu.tick(&mut *link, 2500).unwrap().controlled, 1);
    }

    /// 200 authenticated reports in one tick, at the deployed capacities: the graph holds `N_MAX`, the
    /// tracking table `T`, the rest is counted, and the tick's work is bounded (every frame read and
    /// verified once, one advisory per tracked vehicle). The wall-clock bound is deliberately generous (a
    /// debug build on a shared machine): it catches a hang or a blow-up, not the budget; the real figure
    /// is `cargo bench -p rsu-runtime --bench tick`.
    #[cfg(feature = "embedded-model")]
    #[test]
    fn a_flood_of_200_reports_is_bounded() {
        use crate::graph::{E_MAX, N_MAX};
        use crate::model::{EMBEDDED_WEIGHTS, NativeActor};
        const T: usize = 64;
        let map = paper();
        let mut tx = Senders::new();
        let actor = NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view());
        let mut rsu = tx.rsu::<_, N_MAX, E_MAX, T>(&map, actor, RsuConfig::default(), &[]);
        let mut link = Link::<{ 1 << 15 }>::new();
        for id in 0..200u32 {
            let path = (id % 12) as u8;
            link.push(&tx.report(report(id, path, 5.0 + (id / 12) as f32 * 6.0)));
        }
        let bytes = link.rx.len();
        assert!(bytes <= RsuConfig::default().max_read_per_tick, "{bytes} B of reports");
        let started = std::time::Instant::now();
        let summary = rsu.tick(&mut *link, 1000).unwrap();
        let elapsed = started.elapsed();
        assert!(link.rx.is_empty(), "every frame was read in the tick");
        assert_eq!(summary.controlled, N_MAX);
        assert_eq!(summary.advised + summary.local_planning, T);
        let s = rsu.stats();
        assert_eq!(s.reports, T as u64);
        assert_eq!(s.rejected_table_full, 200 - T as u64);
        assert_eq!(s.over_capacity, (T - N_MAX) as u64);
        assert_eq!(advisories(&mut link, &tx.keys).len(), T);
        std::println!("one tick, 200 reports, N_MAX = {N_MAX}: {elapsed:?} (debug build)");
        assert!(elapsed < std::time::Duration::from_secs(5), "one tick took {elapsed:?}");
    }

    /// A store shared between an RSU and its restarted successor, counting writes; `fail` makes the next
    /// loads and stores fail.
    #[derive(Clone, Default)]
    struct SharedStore(std::rc::Rc<core::cell::RefCell<(Option<PersistentState>, usize, bool)>>);
    impl StateStore for SharedStore {
        type Error = &'static str;
        fn load(&mut self) -> Result<PersistentState, Self::Error> {
            let inner = self.0.borrow();
            if inner.2 { Err("flash read failed") } else { Ok(inner.0.unwrap_or_default()) }
        }
        fn store(&mut self, state: &PersistentState) -> Result<(), Self::Error> {
            let mut inner = self.0.borrow_mut();
            if inner.2 {
                return Err("flash write failed");
            }
            inner.0 = Some(*state);
            inner.1 += 1;
            Ok(())
        }
    }
    impl SharedStore {
        fn writes(&self) -> usize {
            self.0.borrow().1
        }
        fn set_failing(&self, failing: bool) {
            self.0.borrow_mut().2 = failing;
        }
    }

    type Restartable<'m> = Rsu<'m, Constant, 4, 12, 16, SharedStore>;

    fn boot<'m>(map: &'m IntersectionMap, tx: &Senders, store: &SharedStore) -> Box<Restartable<'m>> {
        let rsu = Rsu::with_store(map, Constant(0.0), RsuConfig::default(), &[0.3], tx.keys.clone(), store.clone());
        Box::new(rsu.unwrap())
    }

    /// The sequence numbers of the advisories the RSU wrote.
    fn advisory_sequences<const B: usize>(link: &mut Link<B>) -> std::vec::Vec<u64> {
        let mut out = std::vec::Vec::new();
        let mut acc = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
        acc.feed(&link.tx, |m| out.push(m.unwrap().frame.sequence));
        link.tx.clear();
        out
    }

    #[test]
    fn an_operator_command_replayed_after_a_restart_is_refused() {
        let map = paper();
        let mut tx = Senders::new();
        let store = SharedStore::default();
        let mut rsu = boot(&map, &tx, &store);
        let command = tx.command(OperatorCommand::SetOmega(0.9));
        assert_eq!(rsu.accept(decode_cobs_frame_copy(&command).as_result(), 1000), Ok(()));
        assert_eq!(rsu.omega(), 0.9);
        drop(rsu);
        // Power cycle: ω is back to the configured 0.5, and the recorded command cannot move it again.
        let mut rsu = boot(&map, &tx, &store);
        assert_eq!(rsu.omega(), 0.5);
        assert_eq!(rsu.accept(decode_cobs_frame_copy(&command).as_result(), 2000), Err(Rejection::Replayed));
        assert_eq!(rsu.omega(), 0.5);
        // The operator's next command is taken.
        let next = tx.command(OperatorCommand::SelectPolicy(0));
        assert_eq!(rsu.accept(decode_cobs_frame_copy(&next).as_result(), 2000), Ok(()));
        assert_eq!(rsu.omega(), 0.3);
        // The same RSU without a store (Volatile) would have taken the replay: that is what the store is for.
        let mut forgetful = tx.rsu::<_, 4, 12, 16>(&map, Constant(0.0), RsuConfig::default(), &[]);
        assert_eq!(forgetful.accept(decode_cobs_frame_copy(&command).as_result(), 2000), Ok(()));
    }

    #[test]
    fn a_command_that_cannot_be_stored_is_not_applied_and_a_store_that_cannot_load_stops_the_start() {
        let map = paper();
        let mut tx = Senders::new();
        let store = SharedStore::default();
        let mut rsu = boot(&map, &tx, &store);
        store.set_failing(true);
        let command = tx.command(OperatorCommand::SetOmega(0.9));
        assert_eq!(rsu.accept(decode_cobs_frame_copy(&command).as_result(), 1000), Err(Rejection::NotPersisted));
        assert_eq!(rsu.omega(), 0.5);
        assert_eq!((rsu.stats().rejected_unpersisted, rsu.stats().operator_commands), (1, 0));
        // Vehicles are still served while the store is down.
        let mut link = SmallLink::new();
        link.push(&tx.report(report(1, 1, 50.0)));
        assert_eq!(rsu.tick(&mut *link, 1000).unwrap().controlled, 1);
        let start = Rsu::<'_, Constant, 4, 12, 16, SharedStore>::with_store(
            &map,
            Constant(0.0),
            RsuConfig::default(),
            &[],
            tx.keys.clone(),
            store.clone(),
        );
        assert_eq!(start.err(), Some("flash read failed"));
        // Once the store works again, the command (never applied, its number never stored) is taken.
        store.set_failing(false);
        assert_eq!(rsu.accept(decode_cobs_frame_copy(&command).as_result(), 1000), Ok(()));
        assert_eq!(rsu.omega(), 0.9);
    }

    #[test]
    fn advisory_numbers_keep_rising_across_restarts_with_one_write_per_block() {
        let map = paper();
        let mut tx = Senders::new();
        let store = SharedStore::default();
        let mut rsu = boot(&map, &tx, &store);
        assert_eq!(store.writes(), 1, "the first block is reserved at start");
        let mut link = SmallLink::new();
        let mut before = std::vec::Vec::new();
        for tick in 0..50u64 {
            for id in 0..3 {
                link.push(&tx.report(report_at(id, id as u8 * 3, 20.0 + tick as f32 * 0.5, 1000 + 100 * tick)));
            }
            rsu.tick(&mut *link, 1000 + 100 * tick).unwrap();
            before.extend(advisory_sequences(&mut link));
        }
        assert_eq!(before.len(), 150);
        assert!(before.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(store.writes(), 1, "150 advisories fit the first block");
        let last = *before.last().unwrap();
        drop(rsu);
        let mut rsu = boot(&map, &tx, &store);
        link.push(&tx.report(report_at(0, 0, 60.0, 6000)));
        rsu.tick(&mut *link, 6000).unwrap();
        let after = advisory_sequences(&mut link);
        assert_eq!(after.len(), 1);
        assert!(after[0] > last, "{} after a restart, {last} before", after[0]);
        assert!(after[0] <= ADVISORY_BLOCK + 1);
        assert_eq!(rsu.persistent_state().advisory_sequence, after[0] + ADVISORY_BLOCK);
    }

    const TAG_LEN_FOR_TESTS: usize = crate::auth::TAG_LEN;

    /// An owned copy of a stuffed frame, decoded.
    struct Owned(heapless::Vec<u8, MAX_COBS_FRAME_LEN>);
    fn decode_cobs_frame_copy(frame: &[u8]) -> Owned {
        Owned(heapless::Vec::from_slice(frame).unwrap())
    }
    impl Owned {
        fn as_result(&mut self) -> Result<Decoded<'_>, DecodeError> {
            crate::message::decode_cobs_frame(&mut self.0)
        }
    }

    /// Un-stuffs a COBS frame into `out`, returning its length.
    fn unstuff(frame: &[u8], out: &mut [u8; MAX_FRAME_LEN]) -> usize {
        let mut copy = heapless::Vec::<u8, MAX_COBS_FRAME_LEN>::from_slice(frame).unwrap();
        let n = copy.len() - 1;
        let len = cobs::decode_in_place(&mut copy[..n]).unwrap();
        out[..len].copy_from_slice(&copy[..len]);
        len
    }
}
