//! What authentication and a flooded tick cost: one report's key derivation and tag check, and one whole
//! RSU tick (read, authenticate, track, select, graph, RGCN, shield, tagged advisories) with 32 and with
//! 200 incoming reports at the deployed capacities (`N_MAX` = 32, 64 tracked).
//!
//! `cargo bench -p rsu-runtime --bench tick`

use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use rsu_runtime::auth::KeySet;
use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::link::MemoryLink;
use rsu_runtime::map::{IntersectionMap, paper_paths};
use rsu_runtime::message::{
    Frame, MAX_COBS_FRAME_LEN, Message, Powertrain, Sender, VehicleReport, decode_cobs_frame, encode_cobs_frame,
};
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use rsu_runtime::rsu::{Rsu, RsuConfig};

/// Room for 200 report frames (~70 B each) and the advisories of one tick.
type Link = MemoryLink<16384, 16384>;

/// Report frames of `n` vehicles spread over the 12 movements, each signed with its vehicle's key.
fn reports(keys: &KeySet, n: u32) -> Vec<u8> {
    let paths = paper_paths();
    let mut out = Vec::new();
    for id in 0..n {
        let path = (id * 5 % 12) as u8;
        let s = 112.0 - (id / 12) as f32 * 6.0 - (id % 3) as f32 * 2.0;
        let ([x_m, y_m], heading_rad) = paths[path as usize].pose_at(s);
        let report = VehicleReport {
            vehicle_id: id,
            timestamp_ms: 1000,
            path,
            position_m: s,
            x_m,
            y_m,
            heading_rad,
            speed_mps: 9.0,
            accel_mps2: 0.0,
            powertrain: if id.is_multiple_of(2) { Powertrain::Petrol } else { Powertrain::Electric },
        };
        let frame = Frame::new(Sender::Vehicle(id), 1, Message::Report(report));
        let mut buf = [0u8; MAX_COBS_FRAME_LEN];
        out.extend_from_slice(encode_cobs_frame(&frame, Some(&keys.vehicle_key(id)), &mut buf).unwrap());
    }
    out
}

fn auth(c: &mut Criterion) {
    let keys = KeySet::derive(b"bench");
    let frame = reports(&keys, 1);
    let mut group = c.benchmark_group("auth");
    group.bench_function("derive_key_and_verify_report", |b| {
        let mut copy = frame.clone();
        let decoded = decode_cobs_frame(&mut copy).unwrap();
        b.iter(|| std::hint::black_box(&decoded).verify(&keys.vehicle_key(std::hint::black_box(0))))
    });
    group.bench_function("decode_and_verify_report", |b| {
        b.iter_batched_ref(
            || frame.clone(),
            |copy| decode_cobs_frame(copy).unwrap().verify(&keys.vehicle_key(0)),
            BatchSize::SmallInput,
        )
    });
    group.finish();
}

fn tick(c: &mut Criterion) {
    let map = IntersectionMap::paper();
    let keys = KeySet::derive(b"bench");
    let mut group = c.benchmark_group("tick");
    for n in [32u32, 200] {
        let bytes = reports(&keys, n);
        group.bench_function(BenchmarkId::from_parameter(format!("{n}_reports")), |b| {
            b.iter_batched(
                || {
                    let actor = NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view());
                    let rsu: Box<Rsu<'_, _, N_MAX, E_MAX, 64>> =
                        Box::new(Rsu::new(&map, actor, RsuConfig::default(), &[], keys.clone()));
                    let mut link = Link::new();
                    link.receive(&bytes).expect("200 reports fit the link");
                    (rsu, link)
                },
                |(mut rsu, mut link)| {
                    let summary = rsu.tick(&mut link, 1000).expect("the link has room for one tick's advisories");
                    assert_eq!(summary.controlled, N_MAX.min(n as usize));
                    (rsu, link)
                },
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, auth, tick);
criterion_main!(benches);
