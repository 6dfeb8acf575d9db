//! Property tests: no byte sequence and no report set panics, no unauthenticated byte sequence is ever
//! accepted, and nothing non-finite leaves the RSU.
#![cfg(feature = "std")]

use proptest::prelude::*;
use rsu_runtime::auth::KeySet;
use rsu_runtime::graph::{E_MAX, N_MAX, RsuGraph, Vehicle};
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::message::{
    AdvisoryKind, Frame, FrameAccumulator, MAX_COBS_FRAME_LEN, Message, Powertrain, Sender, VehicleReport,
    decode_cobs_frame, decode_frame, encode_cobs_frame,
};
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor, Policy};
use rsu_runtime::rsu::{Rsu, RsuConfig};
use rsu_runtime::weights::ActorWeights;

fn any_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -200.0f32..200.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => any::<f32>(),
    ]
}

fn any_report() -> impl Strategy<Value = VehicleReport> {
    let timestamp = prop_oneof![3 => 0u64..2500, 1 => any::<u64>()];
    (0u32..64, timestamp, 0u8..16, any_f32(), any_f32(), any_f32(), any_f32(), any_f32(), any_f32(), any::<bool>())
        .prop_map(|(id, t, path, s, x, y, h, v, a, e)| VehicleReport {
            vehicle_id: id,
            timestamp_ms: t,
            path,
            position_m: s,
            x_m: x,
            y_m: y,
            heading_rad: h,
            speed_mps: v,
            accel_mps2: a,
            powertrain: if e { Powertrain::Electric } else { Powertrain::Petrol },
        })
}

/// A plausible vehicle on the paper map: finite values in range.
fn valid_vehicle() -> impl Strategy<Value = Vehicle> {
    (
        0u32..1000,
        0u8..12,
        0.0f32..160.0,
        -60.0f32..60.0,
        -60.0f32..60.0,
        -4.0f32..4.0,
        0.0f32..15.0,
        -5.0f32..5.0,
        any::<bool>(),
    )
        .prop_map(|(id, path, s, x, y, h, v, a, e)| Vehicle {
            id,
            path,
            s_m: s,
            xy_m: [x, y],
            heading_rad: h,
            speed_mps: v,
            accel_mps2: a,
            powertrain: if e { Powertrain::Electric } else { Powertrain::Petrol },
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn decoding_any_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = decode_frame(&bytes);
        let mut copy = bytes.clone();
        let _ = decode_cobs_frame(&mut copy);
        let mut acc = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
        acc.feed(&bytes, |_| {});
        let _ = IntersectionMap::from_postcard(&bytes);
        let _ = ActorWeights::from_blob_boxed(&bytes);
    }

    #[test]
    fn unauthenticated_bytes_are_never_accepted(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let map = IntersectionMap::paper();
        let actor = NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view());
        let mut rsu: Box<Rsu<'_, _, N_MAX, E_MAX, 64>> =
            Box::new(Rsu::new(&map, actor, RsuConfig::default(), &[0.2, 0.8], KeySet::derive(b"properties")));
        let mut acc = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
        acc.feed(&bytes, |m| { let _ = rsu.accept(m, 1000); });
        let stats = rsu.stats();
        prop_assert_eq!((stats.reports, stats.operator_commands), (0, 0));
        prop_assert_eq!(rsu.omega(), 0.5);
    }

    #[test]
    fn valid_reports_round_trip(report in any_report(), sequence in any::<u64>()) {
        let keys = KeySet::derive(b"properties");
        let key = keys.vehicle_key(report.vehicle_id);
        let frame = Frame::new(Sender::Vehicle(report.vehicle_id), sequence, Message::Report(report));
        let mut buf = [0u8; MAX_COBS_FRAME_LEN];
        let encoded = encode_cobs_frame(&frame, Some(&key), &mut buf).unwrap();
        let mut copy = encoded.to_vec();
        match decode_cobs_frame(&mut copy) {
            Ok(decoded) => {
                prop_assert!(report.validate().is_ok());
                prop_assert_eq!(decoded.frame, frame);
                prop_assert!(decoded.verify(&key));
            }
            Err(_) => prop_assert!(report.validate().is_err()),
        }
    }

    #[test]
    fn graphs_have_finite_features_and_consistent_edges(vehicles in proptest::collection::vec(valid_vehicle(), 0..32)) {
        let map = IntersectionMap::paper();
        let mut unique = vehicles.clone();
        unique.sort_by_key(|v| v.id);
        unique.dedup_by_key(|v| v.id);
        let mut graph = Box::new(RsuGraph::new());
        graph.build(&map, &unique, 0.5).unwrap();
        for e in graph.edges() {
            prop_assert!(e.source != e.target);
            prop_assert!(e.features.iter().all(|f| f.is_finite()));
            prop_assert!(e.features[0] > 0.0 && e.features[0] <= 10.0 + 1e-3);
            prop_assert!(e.features[1] > -1.0 - 1e-6 && e.features[1] <= 1.0 + 1e-6);
        }
        prop_assert!(graph.edges().windows(2).all(|w| (w[0].target, w[0].relation, w[0].source) < (w[1].target, w[1].relation, w[1].source)));
        let mut actor = Box::new(NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view()));
        let mut out = [0.0f32; N_MAX];
        let Ok(()) = Policy::<N_MAX, E_MAX>::infer(&mut *actor, &graph, &mut out);
        prop_assert!(out.iter().all(|a| a.is_finite() && (-5.0..=5.0).contains(a)));
    }

    #[test]
    fn any_report_set_gets_finite_bounded_advice(reports in proptest::collection::vec(any_report(), 0..120), omega in any_f32()) {
        let map = IntersectionMap::paper();
        let actor = NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view());
        let config = RsuConfig { omega, ..RsuConfig::default() };
        let keys = KeySet::derive(b"properties");
        let mut rsu: Box<Rsu<'_, _, N_MAX, E_MAX, 64>> = Box::new(Rsu::new(&map, actor, config, &[0.2, 0.8], keys.clone()));
        for (sequence, r) in reports.iter().enumerate() {
            let frame = Frame::new(Sender::Vehicle(r.vehicle_id), sequence as u64 + 1, Message::Report(*r));
            let mut buf = [0u8; MAX_COBS_FRAME_LEN];
            let encoded = encode_cobs_frame(&frame, Some(&keys.vehicle_key(r.vehicle_id)), &mut buf).unwrap();
            let _ = rsu.accept(decode_cobs_frame(encoded), 1000);
        }
        let stats = rsu.stats();
        let refused = stats.rejected_frames + stats.rejected_not_fresh + stats.rejected_unknown_path
            + stats.rejected_implausible + stats.rejected_time_backwards + stats.rejected_jump + stats.rejected_table_full;
        prop_assert_eq!(stats.reports + refused, reports.len() as u64);
        let mut advised = 0usize;
        let summary = rsu.decide(1000, |a| {
            if let AdvisoryKind::Accelerate { accel_mps2, .. } = a.kind {
                assert!(accel_mps2.is_finite() && (-5.0..=5.0).contains(&accel_mps2));
                advised += 1;
            }
            Ok::<(), ()>(())
        }).unwrap();
        prop_assert_eq!(summary.advised, advised);
        prop_assert!(summary.controlled <= N_MAX);
    }
}
