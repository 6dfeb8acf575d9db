//! Liveness under adversarial policies: random traffic on the paper map, driven by the RSU (reports through
//! the wire format and its authentication, the liveness watcher, the shield) in a simple kinematic stepping.
//! Whatever the policy proposes (hold, brake, throttle, saturated noise, a sign flip at ω ≥ 0.5), every
//! vehicle gets through and leaves within a bound.
//!
//! The stepping is deliberately unkind: a vehicle told to plan locally (or told nothing) brakes as hard as a
//! local planner may (4.5 m/s²), so only the RSU's advice ever moves a vehicle.

use proptest::prelude::*;
use rsu_runtime::adversarial::{Adversary, CONTRACT_BOUNDS, Kind, OmegaFlip};
use rsu_runtime::auth::KeySet;
use rsu_runtime::graph::{Graph, VEHICLE_LENGTH_M};
use rsu_runtime::map::{IntersectionMap, PathGeometry, paper_paths};
use rsu_runtime::message::{
    AdvisoryKind, Frame, MAX_COBS_FRAME_LEN, Message, Powertrain, Sender, VehicleReport, decode_cobs_frame,
    encode_cobs_frame,
};
use rsu_runtime::model::Policy;
use rsu_runtime::rsu::{Rsu, RsuConfig};

/// Controlled vehicles (and edges) of the RSU under test.
const N: usize = 16;
const E: usize = N * (N - 1);
/// Step, ms.
const DT_MS: u64 = 100;
/// A local planner's (and an unadvised vehicle's) braking here, m/s².
const LOCAL_BRAKE_MPS2: f32 = 4.5;
/// The longest any vehicle may take from appearing to leaving, s.
const MAX_SOJOURN_S: f32 = 180.0;

struct Car {
    id: u32,
    path: u8,
    s_m: f32,
    speed_mps: f32,
    appeared_ms: u64,
    sequence: u64,
}

/// The adversaries of issue 23, by index.
enum Any {
    Plain(Adversary),
    Flipped(OmegaFlip<Adversary>),
}

impl Any {
    fn of(index: u8, seed: u64) -> Self {
        match index % 5 {
            0 => Any::Plain(Adversary::hold()),
            1 => Any::Plain(Adversary::brake()),
            2 => Any::Plain(Adversary::throttle()),
            3 => Any::Plain(Adversary::new(Kind::Noise, CONTRACT_BOUNDS, seed)),
            // At the RSU's ω 0.5: full throttle flipped into full braking.
            _ => Any::Flipped(OmegaFlip::new(Adversary::throttle())),
        }
    }
}

impl Policy<N, E> for Any {
    type Error = core::convert::Infallible;
    fn infer(&mut self, graph: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        match self {
            Any::Plain(p) => p.infer(graph, out),
            Any::Flipped(p) => p.infer(graph, out),
        }
    }
    fn bounds(&self) -> (f32, f32) {
        CONTRACT_BOUNDS
    }
}

/// A small deterministic generator for the spawns (the scenario is the property's input).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn chance(&mut self, p: f64) -> bool {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 <= p
    }
}

/// What a run did: (vehicles spawned, vehicles left, longest sojourn s, ticks, fallback entries).
struct Outcome {
    spawned: usize,
    left: usize,
    longest_s: f32,
    entries: u64,
}

/// Spawns vehicles for `spawn_s` (probability `rate` per approach and step, when the approach's first 25 m
/// are clear), then steps until the junction is empty or `spawn_s + 300 s` have passed.
fn run(policy: Any, seed: u64, rate: f64, spawn_s: u64) -> Outcome {
    let map = IntersectionMap::paper();
    let geometry: heapless::Vec<PathGeometry, 12> = paper_paths();
    let keys = KeySet::derive(b"liveness property");
    let mut rsu: Box<Rsu<'_, Any, N, E, 64>> =
        Box::new(Rsu::new(&map, policy, RsuConfig::default(), &[], keys.clone()));
    let mut rng = Rng(seed | 1);
    let mut cars: Vec<Car> = Vec::new();
    let (mut spawned, mut left, mut longest_s) = (0usize, 0usize, 0.0f32);
    let mut next_id = 1u32;
    let end_ms = (spawn_s + 300) * 1000;
    let limit = map.speed_limit_mps();
    let mut now_ms = 1000u64;
    while now_ms < end_ms {
        if now_ms < spawn_s * 1000 {
            for approach in 0..4u8 {
                let clear = cars.iter().all(|c| map.path(c.path).unwrap().approach != approach || c.s_m > 25.0);
                if clear && rng.chance(rate) {
                    let path = 3 * approach + (rng.next() % 3) as u8;
                    cars.push(Car { id: next_id, path, s_m: 0.0, speed_mps: 8.0, appeared_ms: now_ms, sequence: 0 });
                    next_id += 1;
                    spawned += 1;
                }
            }
        } else if cars.is_empty() {
            break;
        }
        for car in cars.iter_mut() {
            let ([x_m, y_m], heading_rad) = geometry[car.path as usize].pose_at(car.s_m);
            let report = VehicleReport {
                vehicle_id: car.id,
                timestamp_ms: now_ms,
                path: car.path,
                position_m: car.s_m,
                x_m,
                y_m,
                heading_rad,
                speed_mps: car.speed_mps,
                accel_mps2: 0.0,
                powertrain: if car.id % 2 == 0 { Powertrain::Electric } else { Powertrain::Petrol },
            };
            car.sequence += 1;
            let frame = Frame::new(Sender::Vehicle(car.id), car.sequence, Message::Report(report));
            let mut buf = [0u8; MAX_COBS_FRAME_LEN];
            let encoded = encode_cobs_frame(&frame, Some(&keys.vehicle_key(car.id)), &mut buf).unwrap();
            rsu.accept(decode_cobs_frame(encoded), now_ms).expect("a plausible authentic report");
        }
        let mut advice: Vec<(u32, f32)> = Vec::new();
        rsu.decide(now_ms, |a| {
            if let AdvisoryKind::Accelerate { accel_mps2, .. } = a.kind {
                advice.push((a.vehicle_id, accel_mps2));
            }
            Ok::<(), ()>(())
        })
        .unwrap();
        let dt = DT_MS as f32 / 1000.0;
        for car in cars.iter_mut() {
            let accel = advice.iter().find(|(id, _)| *id == car.id).map_or(-LOCAL_BRAKE_MPS2, |&(_, a)| a);
            let next = (car.speed_mps + accel * dt).clamp(0.0, limit);
            car.s_m += 0.5 * (car.speed_mps + next) * dt;
            car.speed_mps = next;
        }
        now_ms += DT_MS;
        cars.retain(|car| {
            let out = car.s_m - VEHICLE_LENGTH_M > map.path(car.path).unwrap().length_m;
            if out {
                left += 1;
                longest_s = longest_s.max((now_ms - car.appeared_ms) as f32 / 1000.0);
            }
            !out
        });
    }
    for car in &cars {
        longest_s = longest_s.max((now_ms - car.appeared_ms) as f32 / 1000.0);
    }
    Outcome { spawned, left, longest_s, entries: rsu.stats().liveness_entries }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 20, ..ProptestConfig::default() })]

    /// Random traffic (up to ~1300 veh/h over the four approaches for 2 minutes), any adversary: every
    /// vehicle leaves, none within more than `MAX_SOJOURN_S`.
    #[test]
    fn no_vehicle_waits_forever_whatever_the_policy(kind in 0u8..5, seed in any::<u64>(), rate in 0.002f64..0.009) {
        let outcome = run(Any::of(kind, seed), seed, rate, 120);
        prop_assert!(outcome.spawned > 0);
        prop_assert_eq!(outcome.left, outcome.spawned, "vehicles still in the junction: policy {}", kind);
        prop_assert!(outcome.longest_s <= MAX_SOJOURN_S, "a vehicle took {} s (policy {})", outcome.longest_s, kind);
    }
}

/// Without the watcher the same stepping parks everybody under a braking policy: the property above is the
/// watcher's doing.
#[test]
fn a_braking_policy_parks_everybody_without_the_watcher_and_not_with_it() {
    let parked = {
        let map = IntersectionMap::paper();
        let keys = KeySet::derive(b"liveness property");
        let mut config = RsuConfig::default();
        config.liveness.enabled = false;
        let mut rsu: Box<Rsu<'_, Any, N, E, 64>> = Box::new(Rsu::new(&map, Any::of(1, 1), config, &[], keys.clone()));
        let ([x_m, y_m], heading_rad) = paper_paths()[1].pose_at(50.0);
        let report = VehicleReport {
            vehicle_id: 1,
            timestamp_ms: 1000,
            path: 1,
            position_m: 50.0,
            x_m,
            y_m,
            heading_rad,
            speed_mps: 0.0,
            accel_mps2: 0.0,
            powertrain: Powertrain::Petrol,
        };
        let mut moved = false;
        for k in 0..600u64 {
            let now_ms = 1000 + k * DT_MS;
            let frame = Frame::new(
                Sender::Vehicle(1),
                k + 1,
                Message::Report(VehicleReport { timestamp_ms: now_ms, ..report }),
            );
            let mut buf = [0u8; MAX_COBS_FRAME_LEN];
            let encoded = encode_cobs_frame(&frame, Some(&keys.vehicle_key(1)), &mut buf).unwrap();
            rsu.accept(decode_cobs_frame(encoded), now_ms).unwrap();
            rsu.decide(now_ms, |a| {
                moved |= matches!(a.kind, AdvisoryKind::Accelerate { accel_mps2, .. } if accel_mps2 > 0.0);
                Ok::<(), ()>(())
            })
            .unwrap();
        }
        assert_eq!(rsu.stats().liveness_entries, 0);
        !moved
    };
    assert!(parked, "off, the watcher still moved a vehicle");
    let outcome = run(Any::of(1, 1), 7, 0.006, 120);
    assert!(outcome.spawned > 5);
    assert_eq!(outcome.left, outcome.spawned);
    assert!(outcome.entries >= outcome.spawned as u64, "every vehicle needed the fallback: {}", outcome.entries);
}
