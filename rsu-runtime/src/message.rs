//! V2X wire messages: typed, versioned, authenticated, postcard-encoded, COBS-framed on byte links.
//!
//! The wire layer is kept apart from the logic (as smoltcp does): a frame is what crosses the radio, and
//! [`decode_frame`] turns bytes into a validated [`Decoded`] frame or a typed [`DecodeError`]. Whether the
//! frame is authentic, authorised and fresh is the receiver's decision ([`crate::rsu::Rsu::accept`]), made
//! with [`Decoded::verify`]. Nothing in here allocates; encoding writes into a caller buffer.
//!
//! # Wire format, version 2
//!
//! A frame, before COBS stuffing, is the postcard encoding of a [`Frame`] followed by a raw 16-byte tag:
//!
//! | field | encoding | |
//! |---|---|---|
//! | `version` | `u8`, one raw byte | `2` ([`WIRE_VERSION`]); read first, so another layout gives [`DecodeError::Version`] |
//! | `sender` | varint variant (0 vehicle, 1 operator, 2 RSU), then the vehicle id as a varint | whose key made the tag |
//! | `sequence` | varint `u64` | per sender, strictly increasing: replay protection |
//! | `message` | varint variant (0 report, 1 advisory, 2 operator command), then the payload | |
//! | tag | 16 raw bytes | HMAC-SHA256 under the sender's key of every byte before it, truncated to 128 bits ([`crate::auth`]) |
//!
//! So the tag covers version, sender, sequence, message kind and payload. An all-zero tag means "not
//! authenticated" (a sender without keys) and is refused as such. Advisories are tagged by the RSU with the
//! addressed vehicle's key, so each vehicle can check the advice meant for it. A version-1 frame (no sender,
//! sequence or tag) is refused as [`DecodeError::Version`].
//!
//! Coordinates are in the intersection frame: metres, origin at the junction centre, x east, y north.
//! Headings are mathematical: radians from +x, counter-clockwise (SUMO's navigational degrees are converted
//! by the sender, see `heading_from_navigational_deg`).
//!
//! # Example
//!
//! A vehicle's report, tagged with its own key, COBS-framed and decoded back; garbage gives a typed error.
//!
//! ```
//! use rsu_runtime::auth::KeySet;
//! use rsu_runtime::message::{
//!     DecodeError, Frame, MAX_COBS_FRAME_LEN, Message, Powertrain, Sender, VehicleReport, decode_cobs_frame,
//!     decode_frame, encode_cobs_frame,
//! };
//!
//! # fn main() -> Result<(), DecodeError> {
//! let keys = KeySet::derive(b"doc example");
//! let key = keys.vehicle_key(7);
//! let report = VehicleReport {
//!     vehicle_id: 7,
//!     timestamp_ms: 1_000,
//!     path: 1,
//!     position_m: 90.0,
//!     x_m: 1.6,
//!     y_m: -17.2,
//!     heading_rad: core::f32::consts::FRAC_PI_2,
//!     speed_mps: 10.0,
//!     accel_mps2: 0.0,
//!     powertrain: Powertrain::Petrol,
//! };
//! let frame = Frame::new(Sender::Vehicle(7), 1, Message::Report(report));
//! let mut buf = [0u8; MAX_COBS_FRAME_LEN];
//! let wire = encode_cobs_frame(&frame, Some(&key), &mut buf).expect("MAX_COBS_FRAME_LEN holds every frame");
//! assert_eq!(wire.last(), Some(&0)); // the frame delimiter
//!
//! let decoded = decode_cobs_frame(wire)?;
//! assert_eq!(decoded.frame, frame);
//! assert!(decoded.verify(&key));
//! assert!(!decoded.verify(&keys.vehicle_key(8)));
//!
//! assert_eq!(decode_frame(&[0x13, 0x37]), Err(DecodeError::Version { found: 0x13 }));
//! assert_eq!(decode_cobs_frame(&mut [0x05, 0x01, 0x00]), Err(DecodeError::Framing));
//! # Ok(())
//! # }
//! ```

use postcard::experimental::max_size::MaxSize;
use serde::{Deserialize, Serialize};

use crate::auth::{self, Key, TAG_LEN, Tag};

/// Version of the wire format. A frame of another version is rejected with [`DecodeError::Version`].
pub const WIRE_VERSION: u8 = 2;

/// Largest encoded frame (postcard [`Frame`] and tag), before COBS stuffing.
pub const MAX_FRAME_LEN: usize = Frame::POSTCARD_MAX_SIZE + TAG_LEN;

/// Largest COBS-stuffed frame including its 0x00 delimiter.
pub const MAX_COBS_FRAME_LEN: usize = MAX_FRAME_LEN + MAX_FRAME_LEN / 254 + 2;

/// Largest plausible position along a path, m. Paths are at most a few hundred metres.
pub const MAX_PATH_POSITION_M: f32 = 1000.0;
/// Largest plausible coordinate magnitude in the intersection frame, m.
pub const MAX_COORDINATE_M: f32 = 5000.0;
/// Largest plausible speed, m/s (180 km/h).
pub const MAX_SPEED_MPS: f32 = 50.0;
/// Largest plausible measured acceleration magnitude, m/s².
pub const MAX_ACCEL_MPS2: f32 = 15.0;

/// Powertrain of a vehicle: only petrol vehicles emit CO₂.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Powertrain {
    /// Internal combustion (petrol); `k = 0` in the node features.
    Petrol,
    /// Battery electric; `k = 1` in the node features.
    Electric,
}

/// What a vehicle tells the RSU every 100 ms.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq)]
pub struct VehicleReport {
    /// Vehicle identifier, unique among vehicles near the junction.
    pub vehicle_id: u32,
    /// Sender's time of the measurement, ms.
    pub timestamp_ms: u64,
    /// Movement (path) through the junction, an index into the intersection map.
    pub path: u8,
    /// Position of the front bumper along the path from the path's start, m.
    pub position_m: f32,
    /// Front-bumper x in the intersection frame, m.
    pub x_m: f32,
    /// Front-bumper y in the intersection frame, m.
    pub y_m: f32,
    /// Heading, radians from +x counter-clockwise.
    pub heading_rad: f32,
    /// Speed, m/s (not negative).
    pub speed_mps: f32,
    /// Measured longitudinal acceleration, m/s².
    pub accel_mps2: f32,
    /// Petrol or electric.
    pub powertrain: Powertrain,
}

/// Why the RSU tells a vehicle to plan on its own.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum LocalPlanningReason {
    /// The proposed manoeuvre failed the safety shield (conflict zone or headway).
    ShieldRejected,
    /// The policy's output was NaN or infinite.
    InvalidPolicyOutput,
    /// More vehicles reported than the RSU controls; this one is farther from the junction.
    OverCapacity,
    /// The report could not be used (unknown path, implausible values).
    InvalidReport,
}

/// What the RSU tells one vehicle.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq)]
pub enum AdvisoryKind {
    /// Follow this longitudinal acceleration until the validity runs out.
    Accelerate {
        /// Acceleration, m/s², inside the policy's `[a_min, a_max]`.
        accel_mps2: f32,
        /// How long the advice stays valid, ms; after that the vehicle falls back to local planning.
        valid_for_ms: u16,
    },
    /// Do not follow the RSU; plan locally.
    UseLocalPlanning(LocalPlanningReason),
}

/// An advisory to one vehicle.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq)]
pub struct Advisory {
    /// Addressed vehicle.
    pub vehicle_id: u32,
    /// RSU time of the decision, ms.
    pub timestamp_ms: u64,
    /// The advice.
    pub kind: AdvisoryKind,
}

/// What the traffic operator can tell the RSU.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq)]
pub enum OperatorCommand {
    /// Set the trade-off weight ω ∈ [0, 1] (1 = efficiency, 0 = emissions).
    SetOmega(f32),
    /// Deploy one of the RSU's configured policies (a Pareto policy chosen offline), by index.
    SelectPolicy(u8),
}

/// Every message that crosses a link.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq)]
pub enum Message {
    /// Vehicle → RSU.
    Report(VehicleReport),
    /// RSU → vehicle.
    Advisory(Advisory),
    /// Operator → RSU.
    Operator(OperatorCommand),
}

/// Who made a frame's tag, and so whose key checks it.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sender {
    /// A vehicle, under its own key `k_id`; it may send only reports about itself.
    Vehicle(u32),
    /// The traffic operator, under the operator key; the only sender of operator commands.
    Operator,
    /// An RSU, sending advisories, each under the addressed vehicle's key.
    Rsu,
}

/// The signed part of a frame: everything the tag covers.
#[derive(Serialize, Deserialize, MaxSize, Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Always [`WIRE_VERSION`] when made by [`Frame::new`].
    pub version: u8,
    /// Whose key made the tag.
    pub sender: Sender,
    /// Sender's sequence number, strictly increasing per sender.
    pub sequence: u64,
    /// The payload.
    pub message: Message,
}

impl Frame {
    /// A frame of the current wire version.
    pub const fn new(sender: Sender, sequence: u64, message: Message) -> Self {
        Self { version: WIRE_VERSION, sender, sequence, message }
    }
}

/// A frame that decoded and whose fields are valid; not yet authenticated.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decoded<'a> {
    /// The signed part.
    pub frame: Frame,
    /// The tag that came with it.
    pub tag: Tag,
    /// The bytes the tag covers.
    signed: &'a [u8],
}

impl Decoded<'_> {
    /// An all-zero tag: the sender did not authenticate the frame.
    pub fn is_untagged(&self) -> bool {
        self.tag.iter().all(|&b| b == 0)
    }

    /// Whether the tag is right for the frame's bytes under `key` (constant-time comparison).
    pub fn verify(&self, key: &Key) -> bool {
        auth::verify(key, self.signed, &self.tag)
    }
}

/// A field of a message that failed validation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Field {
    /// `VehicleReport::position_m`
    Position,
    /// `VehicleReport::x_m` or `y_m`
    Coordinates,
    /// `VehicleReport::heading_rad`
    Heading,
    /// `VehicleReport::speed_mps`
    Speed,
    /// `VehicleReport::accel_mps2`
    Acceleration,
    /// `Advisory` acceleration
    AdvisedAcceleration,
    /// `OperatorCommand::SetOmega`
    Omega,
}

/// Why a frame was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecodeError {
    /// The bytes are not a postcard `Frame` (truncated, garbage, unknown variant).
    Malformed,
    /// COBS framing is broken.
    Framing,
    /// A well-formed frame of an unsupported wire version.
    Version {
        /// The version the frame carried.
        found: u8,
    },
    /// A field is NaN, infinite or out of its plausible range.
    InvalidField(Field),
    /// A frame longer than [`MAX_COBS_FRAME_LEN`].
    TooLong,
}

impl core::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            DecodeError::Malformed => write!(f, "malformed frame (not a postcard-encoded Frame)"),
            DecodeError::Framing => write!(f, "broken COBS framing"),
            DecodeError::Version { found } => {
                write!(f, "unsupported wire version {found} (this RSU speaks {WIRE_VERSION})")
            }
            DecodeError::InvalidField(field) => write!(f, "invalid field {field:?}: NaN, infinite or out of range"),
            DecodeError::TooLong => write!(f, "frame longer than {MAX_COBS_FRAME_LEN} bytes"),
        }
    }
}

impl core::error::Error for DecodeError {}

fn in_range(value: f32, lo: f32, hi: f32) -> bool {
    // NaN fails both comparisons, infinities fail one.
    value >= lo && value <= hi
}

impl VehicleReport {
    /// Checks every float field for finiteness and plausibility.
    pub fn validate(&self) -> Result<(), Field> {
        if !in_range(self.position_m, -MAX_PATH_POSITION_M, MAX_PATH_POSITION_M) {
            return Err(Field::Position);
        }
        if !in_range(self.x_m, -MAX_COORDINATE_M, MAX_COORDINATE_M)
            || !in_range(self.y_m, -MAX_COORDINATE_M, MAX_COORDINATE_M)
        {
            return Err(Field::Coordinates);
        }
        // Any finite heading is accepted (it is wrapped); absurd magnitudes are not.
        if !in_range(self.heading_rad, -100.0, 100.0) {
            return Err(Field::Heading);
        }
        if !in_range(self.speed_mps, 0.0, MAX_SPEED_MPS) {
            return Err(Field::Speed);
        }
        if !in_range(self.accel_mps2, -MAX_ACCEL_MPS2, MAX_ACCEL_MPS2) {
            return Err(Field::Acceleration);
        }
        Ok(())
    }
}

impl Message {
    /// Checks the payload's fields.
    pub fn validate(&self) -> Result<(), Field> {
        match self {
            Message::Report(report) => report.validate(),
            Message::Advisory(advisory) => match advisory.kind {
                AdvisoryKind::Accelerate { accel_mps2, .. } if !accel_mps2.is_finite() => {
                    Err(Field::AdvisedAcceleration)
                }
                _ => Ok(()),
            },
            Message::Operator(OperatorCommand::SetOmega(omega)) if !in_range(*omega, 0.0, 1.0) => Err(Field::Omega),
            Message::Operator(_) => Ok(()),
        }
    }
}

/// Decodes one un-stuffed frame (postcard bytes and tag) and validates its fields.
pub fn decode_frame(bytes: &[u8]) -> Result<Decoded<'_>, DecodeError> {
    // The version is the first byte (a u8 is one raw byte in postcard); checking it first gives a
    // version error rather than "malformed" for frames of another layout.
    match bytes.first() {
        None => return Err(DecodeError::Malformed),
        Some(&version) if version != WIRE_VERSION => return Err(DecodeError::Version { found: version }),
        Some(_) => {}
    }
    let Some(split) = bytes.len().checked_sub(TAG_LEN) else { return Err(DecodeError::Malformed) };
    let (signed, tag_bytes) = bytes.split_at(split);
    let (frame, rest): (Frame, &[u8]) = postcard::take_from_bytes(signed).map_err(|_| DecodeError::Malformed)?;
    if !rest.is_empty() {
        return Err(DecodeError::Malformed);
    }
    frame.message.validate().map_err(DecodeError::InvalidField)?;
    let mut tag = [0u8; TAG_LEN];
    tag.copy_from_slice(tag_bytes);
    Ok(Decoded { frame, tag, signed })
}

/// Decodes one COBS-stuffed frame in place (with or without its trailing 0x00).
pub fn decode_cobs_frame(stuffed: &mut [u8]) -> Result<Decoded<'_>, DecodeError> {
    if stuffed.len() > MAX_COBS_FRAME_LEN {
        return Err(DecodeError::TooLong);
    }
    let len = cobs::decode_in_place(stuffed).map_err(|_| DecodeError::Framing)?;
    decode_frame(&stuffed[..len])
}

/// Encodes `frame` and its tag under `key` as a COBS frame terminated by 0x00 into `buf`, returning the
/// used part. With no key the tag is all zeros: such a frame is refused by an RSU as unauthenticated (for
/// tests and for measuring what an unkeyed sender gets).
pub fn encode_cobs_frame<'a>(frame: &Frame, key: Option<&Key>, buf: &'a mut [u8]) -> Result<&'a mut [u8], EncodeError> {
    let mut raw = [0u8; MAX_FRAME_LEN];
    let n =
        postcard::to_slice(frame, &mut raw[..Frame::POSTCARD_MAX_SIZE]).map_err(|_| EncodeError::BufferTooSmall)?.len();
    let tag = key.map_or([0u8; TAG_LEN], |k| auth::tag(k, &raw[..n]));
    // In bounds: n ≤ Frame::POSTCARD_MAX_SIZE = MAX_FRAME_LEN − TAG_LEN.
    raw[n..n + TAG_LEN].copy_from_slice(&tag);
    let len = cobs::try_encode(&raw[..n + TAG_LEN], buf).map_err(|_| EncodeError::BufferTooSmall)?;
    let Some(delimiter) = buf.get_mut(len) else { return Err(EncodeError::BufferTooSmall) };
    *delimiter = 0;
    Ok(&mut buf[..=len])
}

/// Encoding failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EncodeError {
    /// The output buffer cannot hold the frame; [`MAX_COBS_FRAME_LEN`] always suffices.
    BufferTooSmall,
}

impl core::fmt::Display for EncodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            EncodeError::BufferTooSmall => {
                write!(f, "output buffer too small for the frame ({MAX_COBS_FRAME_LEN} bytes always suffice)")
            }
        }
    }
}

impl core::error::Error for EncodeError {}

/// Splits a byte stream into COBS frames at 0x00 delimiters, in a fixed buffer.
///
/// Bytes of a frame longer than the buffer are dropped up to the next delimiter and reported once as
/// [`DecodeError::TooLong`], so one oversized frame cannot wedge the link.
#[derive(Debug)]
pub struct FrameAccumulator<const B: usize> {
    buf: [u8; B],
    len: usize,
    overflowed: bool,
}

impl<const B: usize> Default for FrameAccumulator<B> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const B: usize> FrameAccumulator<B> {
    /// An empty accumulator.
    pub const fn new() -> Self {
        Self { buf: [0; B], len: 0, overflowed: false }
    }

    /// Feeds bytes; calls `on_frame` with each complete frame's decode result.
    pub fn feed(&mut self, mut bytes: &[u8], mut on_frame: impl FnMut(Result<Decoded<'_>, DecodeError>)) {
        while let Some((&byte, rest)) = bytes.split_first() {
            bytes = rest;
            if byte == 0 {
                if self.overflowed {
                    on_frame(Err(DecodeError::TooLong));
                } else if self.len > 0 {
                    on_frame(decode_cobs_frame(&mut self.buf[..self.len]));
                }
                self.len = 0;
                self.overflowed = false;
            } else if self.len < B {
                self.buf[self.len] = byte;
                self.len += 1;
            } else {
                self.overflowed = true;
            }
        }
    }
}

/// Converts SUMO's navigational angle (degrees, 0 = north, clockwise) to a mathematical heading
/// (radians from +x, counter-clockwise), wrapped to (−π, π].
pub fn heading_from_navigational_deg(angle_deg: f32) -> f32 {
    wrap_angle((90.0 - angle_deg) * (core::f32::consts::PI / 180.0))
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(angle: f32) -> f32 {
    use core::f32::consts::PI;
    if !angle.is_finite() {
        return 0.0;
    }
    let two_pi = 2.0 * PI;
    let mut a = libm::fmodf(angle, two_pi);
    if a <= -PI {
        a += two_pi;
    } else if a > PI {
        a -= two_pi;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::auth::KeySet;

    fn report() -> VehicleReport {
        VehicleReport {
            vehicle_id: 7,
            timestamp_ms: 1234,
            path: 4,
            position_m: 80.5,
            x_m: 1.6,
            y_m: -20.0,
            heading_rad: core::f32::consts::FRAC_PI_2,
            speed_mps: 10.0,
            accel_mps2: -1.0,
            powertrain: Powertrain::Electric,
        }
    }

    fn keys() -> KeySet {
        KeySet::derive(b"message tests")
    }

    /// The un-stuffed bytes of `frame` with its tag under `key`.
    fn raw(frame: &Frame, key: Option<&Key>, out: &mut [u8; MAX_FRAME_LEN]) -> usize {
        let mut stuffed = [0u8; MAX_COBS_FRAME_LEN];
        let enc = encode_cobs_frame(frame, key, &mut stuffed).unwrap();
        let n = enc.len();
        let len = cobs::decode_in_place(&mut enc[..n - 1]).unwrap();
        out[..len].copy_from_slice(&stuffed[..len]);
        len
    }

    #[test]
    fn report_round_trips_through_cobs_and_verifies() {
        let keys = keys();
        let key = keys.vehicle_key(7);
        let mut buf = [0u8; MAX_COBS_FRAME_LEN];
        let frame = Frame::new(Sender::Vehicle(7), 42, Message::Report(report()));
        let encoded = encode_cobs_frame(&frame, Some(&key), &mut buf).unwrap();
        assert_eq!(*encoded.last().unwrap(), 0);
        assert!(!encoded[..encoded.len() - 1].contains(&0));
        assert!(encoded.len() <= MAX_COBS_FRAME_LEN);
        let mut copy = [0u8; MAX_COBS_FRAME_LEN];
        copy[..encoded.len()].copy_from_slice(encoded);
        let decoded = decode_cobs_frame(&mut copy[..encoded.len()]).unwrap();
        assert_eq!(decoded.frame, frame);
        assert!(!decoded.is_untagged());
        assert!(decoded.verify(&key));
        assert!(!decoded.verify(&keys.vehicle_key(8)));
        assert!(!decoded.verify(keys.operator_key()));
    }

    #[test]
    fn the_tag_covers_every_byte() {
        let keys = keys();
        let key = keys.vehicle_key(7);
        let mut bytes = [0u8; MAX_FRAME_LEN];
        let n = raw(&Frame::new(Sender::Vehicle(7), 300, Message::Report(report())), Some(&key), &mut bytes);
        for i in 0..n {
            for bit in 0..8 {
                let mut flipped = bytes;
                flipped[i] ^= 1 << bit;
                // Either the frame no longer decodes, or it decodes and fails verification.
                if let Ok(d) = decode_frame(&flipped[..n]) {
                    assert!(!d.verify(&key), "byte {i} bit {bit} not covered");
                }
            }
        }
    }

    #[test]
    fn unkeyed_frames_have_a_zero_tag() {
        let mut bytes = [0u8; MAX_FRAME_LEN];
        let n =
            raw(&Frame::new(Sender::Operator, 1, Message::Operator(OperatorCommand::SetOmega(0.3))), None, &mut bytes);
        let d = decode_frame(&bytes[..n]).unwrap();
        assert!(d.is_untagged());
        assert!(!d.verify(keys().operator_key()));
    }

    #[test]
    fn wrong_version_is_a_typed_error() {
        let frame = Frame {
            version: 9,
            ..Frame::new(Sender::Operator, 1, Message::Operator(OperatorCommand::SelectPolicy(1)))
        };
        let mut bytes = [0u8; MAX_FRAME_LEN];
        let n = raw(&frame, None, &mut bytes);
        assert_eq!(decode_frame(&bytes[..n]), Err(DecodeError::Version { found: 9 }));
        // A version-1 frame (version byte, then the message, no sender, sequence or tag).
        assert_eq!(decode_frame(&[1, 2, 1, 1]), Err(DecodeError::Version { found: 1 }));
    }

    #[test]
    fn truncated_and_trailing_bytes_are_malformed() {
        let key = keys().vehicle_key(7);
        let mut bytes = [0u8; MAX_FRAME_LEN];
        let n = raw(&Frame::new(Sender::Vehicle(7), 1, Message::Report(report())), Some(&key), &mut bytes);
        for cut in 0..n {
            // A cut frame may still parse when the cut eats only tag bytes; then the tag cannot verify.
            if let Ok(d) = decode_frame(&bytes[..cut]) {
                assert!(!d.verify(&key), "cut at {cut}");
            }
        }
        let mut longer = [0u8; MAX_FRAME_LEN + 1];
        longer[..n].copy_from_slice(&bytes[..n]);
        assert!(decode_frame(&longer[..n + 1]).is_err() || !decode_frame(&longer[..n + 1]).unwrap().verify(&key));
        assert_eq!(decode_frame(&[]), Err(DecodeError::Malformed));
        assert_eq!(decode_frame(&[WIRE_VERSION; TAG_LEN]), Err(DecodeError::Malformed));
    }

    #[test]
    fn invalid_fields_are_named() {
        type Mutation = fn(&mut VehicleReport);
        let cases: [(Mutation, Field); 9] = [
            (|r| r.speed_mps = f32::NAN, Field::Speed),
            (|r| r.speed_mps = -1.0, Field::Speed),
            (|r| r.speed_mps = 51.0, Field::Speed),
            (|r| r.position_m = f32::INFINITY, Field::Position),
            (|r| r.position_m = -1e4, Field::Position),
            (|r| r.x_m = 1e9, Field::Coordinates),
            (|r| r.y_m = f32::NAN, Field::Coordinates),
            (|r| r.heading_rad = f32::INFINITY, Field::Heading),
            (|r| r.accel_mps2 = f32::NEG_INFINITY, Field::Acceleration),
        ];
        let key = keys().vehicle_key(7);
        for (mutate, field) in cases {
            let mut r = report();
            mutate(&mut r);
            let mut bytes = [0u8; MAX_FRAME_LEN];
            let n = raw(&Frame::new(Sender::Vehicle(7), 1, Message::Report(r)), Some(&key), &mut bytes);
            assert_eq!(decode_frame(&bytes[..n]), Err(DecodeError::InvalidField(field)));
        }
        for omega in [1.5, -0.1, f32::NAN] {
            let mut bytes = [0u8; MAX_FRAME_LEN];
            let frame = Frame::new(Sender::Operator, 1, Message::Operator(OperatorCommand::SetOmega(omega)));
            let n = raw(&frame, None, &mut bytes);
            assert_eq!(decode_frame(&bytes[..n]), Err(DecodeError::InvalidField(Field::Omega)));
        }
    }

    #[test]
    fn accumulator_splits_frames_and_survives_garbage() {
        let keys = keys();
        let mut stream = [0u8; 3 * MAX_COBS_FRAME_LEN + 8];
        let mut at = 0;
        let frames = [
            (Frame::new(Sender::Vehicle(7), 1, Message::Report(report())), keys.vehicle_key(7)),
            (
                Frame::new(Sender::Operator, 1, Message::Operator(OperatorCommand::SetOmega(0.25))),
                keys.operator_key().clone(),
            ),
        ];
        for (frame, key) in &frames {
            let mut buf = [0u8; MAX_COBS_FRAME_LEN];
            let enc = encode_cobs_frame(frame, Some(key), &mut buf).unwrap();
            stream[at..at + enc.len()].copy_from_slice(enc);
            at += enc.len();
        }
        // Garbage frame, then the stream again in tiny chunks.
        stream[at..at + 4].copy_from_slice(&[0x13, 0x37, 0x42, 0x00]);
        at += 4;
        let mut acc = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
        let mut ok = 0;
        let mut err = 0;
        for chunk in stream[..at].chunks(3) {
            acc.feed(chunk, |r| match r {
                Ok(d) => {
                    let (_, key) = &frames[ok];
                    assert!(d.verify(key));
                    ok += 1
                }
                Err(_) => err += 1,
            });
        }
        assert_eq!((ok, err), (2, 1));
    }

    #[test]
    fn oversized_frame_is_reported_once() {
        let mut acc = FrameAccumulator::<16>::new();
        let mut results = [None; 4];
        let mut n = 0;
        let long = [0x55u8; 40];
        acc.feed(&long, |r| {
            results[n] = Some(r.map(|d| d.frame));
            n += 1
        });
        acc.feed(&[0], |r| {
            results[n] = Some(r.map(|d| d.frame));
            n += 1
        });
        assert_eq!(n, 1);
        assert_eq!(results[0], Some(Err(DecodeError::TooLong)));
    }

    #[test]
    fn navigational_angles_convert() {
        use core::f32::consts::{FRAC_PI_2, PI};
        assert!((heading_from_navigational_deg(0.0) - FRAC_PI_2).abs() < 1e-6); // north
        assert!(heading_from_navigational_deg(90.0).abs() < 1e-6); // east
        assert!((heading_from_navigational_deg(180.0) + FRAC_PI_2).abs() < 1e-6); // south
        assert!((heading_from_navigational_deg(270.0).abs() - PI).abs() < 1e-6); // west
        assert_eq!(wrap_angle(f32::NAN), 0.0);
    }
}
