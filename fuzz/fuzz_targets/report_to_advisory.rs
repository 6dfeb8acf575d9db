//! The whole path, report → graph → inference → shield → advisory, under a fuzzed mix of authenticated
//! reports (plausible and not), operator commands, tampered frames, replays, garbage bytes and time steps.
//! The fuzzer cannot forge tags, so the target signs what it generates, as the vehicles would.
//!
//! After every tick: every advisory on the link decodes, verifies under its vehicle's key and, when it is
//! an acceleration, is finite and inside the actor's bounds; the graph never exceeds `N_MAX`; and
//! unauthenticated input never changes ω.
#![no_main]

use libfuzzer_sys::arbitrary::{Result, Unstructured};
use libfuzzer_sys::fuzz_target;
use rsu_runtime::auth::KeySet;
use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::link::MemoryLink;
use rsu_runtime::map::{IntersectionMap, PathGeometry, paper_paths};
use rsu_runtime::message::{
    AdvisoryKind, Frame, FrameAccumulator, MAX_COBS_FRAME_LEN, Message, OperatorCommand, Powertrain, Sender,
    VehicleReport, encode_cobs_frame,
};
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use rsu_runtime::rsu::{Rsu, RsuConfig};

const TRACKED: usize = 48;

/// Received bytes beyond its 64 KiB are dropped, as a radio's receive buffer would; the RSU drains at most
/// `max_read_per_tick` (16 KiB) per tick, and one tick's advisories fit the 16 KiB it writes into.
type Link = MemoryLink<65536, 16384>;

/// A float that is usually plausible and sometimes anything at all.
fn float(u: &mut Unstructured<'_>, lo: f32, hi: f32) -> Result<f32> {
    Ok(match u.int_in_range(0u8..=7)? {
        0 => f32::from_bits(u.arbitrary()?),
        1 => [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, f32::MAX, f32::MIN_POSITIVE][u.choose_index(6)?],
        _ => lo + (hi - lo) * (u.arbitrary::<u16>()? as f32 / u16::MAX as f32),
    })
}

fn report(u: &mut Unstructured<'_>, paths: &[PathGeometry], now_ms: u64) -> Result<VehicleReport> {
    let vehicle_id = u.int_in_range(0u32..=70)?;
    let path = u.int_in_range(0u8..=13)?;
    let position_m = float(u, -5.0, 200.0)?;
    // On the path's centre-line when the path exists and the position is finite, so many reports pass.
    let ([x, y], heading) = match paths.get(path as usize) {
        Some(g) if position_m.is_finite() => g.pose_at(position_m),
        _ => ([0.0, 0.0], 0.0),
    };
    let (x_m, y_m, heading_rad) = if u.ratio(1u8, 8)? {
        (float(u, -300.0, 300.0)?, float(u, -300.0, 300.0)?, float(u, -4.0, 4.0)?)
    } else {
        (x, y, heading)
    };
    let age: i16 = u.arbitrary()?;
    Ok(VehicleReport {
        vehicle_id,
        timestamp_ms: now_ms.saturating_add_signed(i64::from(age) / 16),
        path,
        position_m,
        x_m,
        y_m,
        heading_rad,
        speed_mps: float(u, 0.0, 16.0)?,
        accel_mps2: float(u, -5.0, 5.0)?,
        powertrain: if u.arbitrary()? { Powertrain::Electric } else { Powertrain::Petrol },
    })
}

fn run(u: &mut Unstructured<'_>) -> Result<()> {
    let map = IntersectionMap::paper();
    let paths = paper_paths();
    let keys = KeySet::derive(b"fuzz report_to_advisory");
    let actor = NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view());
    let mut rsu: Box<Rsu<'_, _, N_MAX, E_MAX, TRACKED>> =
        Box::new(Rsu::new(&map, actor, RsuConfig::default(), &[0.1, 0.9], keys.clone()));
    let mut link = Link::new();
    let mut now_ms: u64 = 1000;
    let mut sequence: u64 = 0;
    let mut last_frame: Vec<u8> = Vec::new();
    let mut omega_by_operator = false;
    let mut buf = [0u8; MAX_COBS_FRAME_LEN];
    for _ in 0..u.int_in_range(1u16..=400)? {
        match u.int_in_range(0u8..=9)? {
            0 => {
                let garbage: &[u8] = u.arbitrary()?;
                let _ = link.receive(garbage);
            }
            1 => {
                let _ = link.receive(&last_frame); // a replay
            }
            2 => {
                let command = if u.arbitrary()? {
                    OperatorCommand::SetOmega(float(u, 0.0, 1.0)?)
                } else {
                    OperatorCommand::SelectPolicy(u.int_in_range(0u8..=3)?)
                };
                sequence += 1;
                let frame = Frame::new(Sender::Operator, sequence, Message::Operator(command));
                if let Ok(bytes) = encode_cobs_frame(&frame, Some(keys.operator_key()), &mut buf) {
                    omega_by_operator = true;
                    last_frame = bytes.to_vec();
                    let _ = link.receive(bytes);
                }
            }
            3 => {
                now_ms += u64::from(u.int_in_range(0u16..=1500)?);
                tick(&mut rsu, &mut link, &keys, now_ms);
            }
            kind => {
                let r = report(u, &paths, now_ms)?;
                // Mostly its own key; sometimes a neighbour's, sometimes none, sometimes a stale number.
                let signer = if kind == 4 { u.int_in_range(0u32..=70)? } else { r.vehicle_id };
                if kind == 5 {
                    sequence = sequence.saturating_sub(u64::from(u.arbitrary::<u8>()?));
                }
                sequence += 1;
                let frame = Frame::new(Sender::Vehicle(signer), sequence, Message::Report(r));
                let key = keys.vehicle_key(signer);
                let key = if kind == 6 && u.ratio(1u8, 4)? { None } else { Some(&key) };
                if let Ok(bytes) = encode_cobs_frame(&frame, key, &mut buf) {
                    let len = bytes.len();
                    if kind == 7 && len > 1 {
                        // Tamper with one byte (keeping the delimiter where it is).
                        let at = u.choose_index(len - 1)?;
                        bytes[at] ^= u.int_in_range(1u8..=255)?;
                    }
                    last_frame = bytes.to_vec();
                    let _ = link.receive(bytes);
                }
            }
        }
    }
    tick(&mut rsu, &mut link, &keys, now_ms + 100);
    if !omega_by_operator {
        assert_eq!(rsu.omega(), RsuConfig::default().omega, "ω moved without an operator frame");
    }
    Ok(())
}

fn tick(rsu: &mut Rsu<'_, NativeActor<'_, N_MAX>, N_MAX, E_MAX, TRACKED>, link: &mut Link, keys: &KeySet, now_ms: u64) {
    let summary = rsu.tick(link, now_ms).expect("one tick's advisories fit the link");
    assert!(summary.controlled <= N_MAX);
    assert!(rsu.graph().nodes().len() <= N_MAX);
    let mut accumulator = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
    let mut advisories = 0;
    accumulator.feed(link.sent(), |result| {
        let decoded = result.expect("the RSU writes only well-formed frames");
        let Message::Advisory(advisory) = decoded.frame.message else { panic!("the RSU wrote a non-advisory") };
        assert!(decoded.verify(&keys.vehicle_key(advisory.vehicle_id)), "advisory not under its vehicle's key");
        if let AdvisoryKind::Accelerate { accel_mps2, .. } = advisory.kind {
            assert!(accel_mps2.is_finite() && (-5.0..=5.0).contains(&accel_mps2), "advised {accel_mps2}");
        }
        advisories += 1;
    });
    assert_eq!(advisories, summary.advised + summary.local_planning);
    assert!(advisories <= TRACKED);
    link.clear_sent();
}

fuzz_target!(|data: &[u8]| {
    let _ = run(&mut Unstructured::new(data));
});
