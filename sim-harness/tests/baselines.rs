//! The baselines against real SUMO, the FCFS reservation logic on its own, and the `baselines` command.

mod common;

use std::path::PathBuf;

use common::harness;

use rsu_runtime::graph::{E_MAX, Graph, N_MAX, Vehicle};
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::message::Powertrain;
use rsu_runtime::model::Policy;
use rsu_runtime::onnx::OnnxFile;
use sim_harness::baselines::{
    BaselineResult, CONTRACT_BOUNDS, FcfsPolicy, FullThrottlePolicy, run_fcfs_baseline,
    run_shield_full_throttle_baseline, run_sumo_baseline,
};
use sim_harness::scenario::{self, JunctionControl, ScenarioSpec};

/// Free-flow travel time of the paper's shortest movement at the speed limit, s.
const FREE_FLOW_S: f64 = 11.8;

fn work_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rsu-baselines-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn sumo_baselines_are_collision_free_and_plausible() {
    let spec = ScenarioSpec::paper().with_duration_s(120.0);
    for control in [JunctionControl::Priority, JunctionControl::AllwayStop, JunctionControl::TrafficLightActuated] {
        let dir = work_dir(control.name());
        let r = run_sumo_baseline(control, &spec, 1, &dir).expect("baseline runs");
        assert_eq!(r.name, control.name());
        assert_eq!(r.collisions, 0, "{r:?}");
        assert!(r.trips >= 20, "{r:?}");
        let mean = r.mean_travel_time_s.unwrap();
        assert!(mean > FREE_FLOW_S && mean < 120.0, "{r:?}");
        assert!(r.p95_travel_time_s.unwrap() >= mean, "{r:?}");
        let co2 = r.co2_per_petrol_trip_g.unwrap();
        assert!((10.0..200.0).contains(&co2), "{r:?}");
        let rate = r.mean_petrol_co2_g_s.unwrap();
        assert!((1.0..6.0).contains(&rate), "{r:?}");
        let speed = r.mean_speed_mps.unwrap();
        assert!(speed > 1.0 && speed < 13.89, "{r:?}");
        assert!(r.fairness_gap_s.is_some());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn fcfs_is_collision_free_and_does_not_deadlock() {
    let spec = ScenarioSpec::paper().with_duration_s(120.0);
    let seed = 1;
    let dir = work_dir("fcfs");
    let r = run_fcfs_baseline(&spec, seed, true, &dir).expect("FCFS runs");
    assert_eq!(r.collisions, 0, "{r:?}");
    let planned = scenario::plan(&spec, seed).unwrap().iter().filter(|v| v.depart_s() < 120.0 - 40.0).count();
    assert!(planned > 10);
    assert!(r.trips as f64 >= 0.8 * planned as f64, "{} trips of {planned} planned before 80 s: {r:?}", r.trips);
    let mean = r.mean_travel_time_s.unwrap();
    assert!(mean > FREE_FLOW_S && mean < 60.0, "{r:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn vehicle(id: u32, path: u8, s_m: f32) -> Vehicle {
    Vehicle {
        id,
        path,
        s_m,
        xy_m: [id as f32 * 50.0, 0.0],
        heading_rad: 0.0,
        speed_mps: 13.89,
        accel_mps2: 0.0,
        powertrain: Powertrain::Petrol,
    }
}

#[test]
fn simultaneous_crossing_requests_get_disjoint_windows() {
    let map = IntersectionMap::paper();
    // South straight (1) and east straight (4) cross.
    let (a, b) = (1u8, 4u8);
    assert!(map.conflict(a, b).is_some());
    let entry = |p: u8| map.path(p).unwrap().entry_m;
    let vehicles = [vehicle(1, a, entry(a) - 40.0), vehicle(2, b, entry(b) - 40.0)];
    let mut graph = Box::new(Graph::<N_MAX, E_MAX>::new());
    graph.build(&map, &vehicles, 0.5).unwrap();
    let mut policy = FcfsPolicy::new(&map);
    let mut out = [0.0f32; N_MAX];
    Policy::<N_MAX, E_MAX>::infer(&mut policy, &graph, &mut out).unwrap();
    let (ra, rb) = (policy.reservation(1).unwrap().clone(), policy.reservation(2).unwrap().clone());
    let wa = ra.windows[usize::from(b)].expect("window of 1 at the crossing with 4");
    let wb = rb.windows[usize::from(a)].expect("window of 2 at the crossing with 1");
    assert!(wa.1 <= wb.0 || wb.1 <= wa.0, "windows overlap: {wa:?} {wb:?}");
    // Ties go to the lower id: vehicle 1 is granted, vehicle 2 is told to arrive later and slows down.
    assert!(ra.granted && !rb.granted, "{ra:?} {rb:?}");
    assert!(rb.slot_s > ra.slot_s);
    assert!(out[1] < 0.0 && out[0] >= 0.0, "{out:?}");
}

#[test]
fn shield_full_throttle_is_collision_free_and_records_its_offered_demand() {
    let (duration, demand, seed) = (60.0, 1200.0, 1);
    let spec = ScenarioSpec::paper_with(duration, demand);
    let dir = work_dir("shield_full_throttle");
    let r = run_shield_full_throttle_baseline(&spec, seed, &dir).expect("shield_full_throttle runs");
    assert_eq!(r.name, "shield_full_throttle");
    assert_eq!(r.collisions, 0, "{r:?}");
    assert!(r.trips > 0, "{r:?}");
    let planned = r.planned.expect("planned vehicles recorded");
    assert_eq!(planned, scenario::plan(&spec, seed).unwrap().len(), "{r:?}");
    assert!(planned >= r.trips, "{r:?}");
    assert_eq!(r.served(), Some(r.trips as f64 / planned as f64));
    assert_eq!((r.demand_veh_h, r.duration_s, r.seed), (Some(demand), Some(duration), Some(seed)), "{r:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn full_throttle_proposes_the_contract_maximum_for_every_vehicle() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../onnx/pareto.onnx");
    let file = OnnxFile::read(std::path::Path::new(model)).expect("the shipped model reads");
    assert_eq!(file.bounds().unwrap(), CONTRACT_BOUNDS, "the baseline's bounds are the exported actor's");
    let map = IntersectionMap::paper();
    let entry = |p: u8| map.path(p).unwrap().entry_m;
    let vehicles = [vehicle(1, 1, entry(1) - 40.0), vehicle(2, 4, entry(4) - 10.0), vehicle(3, 1, entry(1) - 70.0)];
    let mut graph = Box::new(Graph::<N_MAX, E_MAX>::new());
    graph.build(&map, &vehicles, 0.5).unwrap();
    let mut policy = FullThrottlePolicy::default();
    assert_eq!(Policy::<N_MAX, E_MAX>::bounds(&policy), CONTRACT_BOUNDS);
    let mut out = [f32::NAN; N_MAX];
    Policy::<N_MAX, E_MAX>::infer(&mut policy, &graph, &mut out).unwrap();
    let n = graph.nodes().len();
    assert_eq!(n, 3);
    assert!(out[..n].iter().all(|&a| a == CONTRACT_BOUNDS.1), "{out:?}");
    assert!(out[n..].iter().all(|&a| a == 0.0), "padding slots must be 0: {out:?}");
}

#[test]
fn older_baselines_files_still_read() {
    let old = r#"[{"name": "priority", "trips": 3, "mean_travel_time_s": 14.0, "p95_travel_time_s": 20.0,
        "co2_per_petrol_trip_g": 30.0, "mean_petrol_co2_g_s": 2.5, "mean_speed_mps": 11.0,
        "fairness_gap_s": null, "collisions": 0}]"#;
    let rows: Vec<BaselineResult> = serde_json::from_str(old).expect("an older baselines.json reads");
    assert_eq!(rows[0].trips, 3);
    assert_eq!((rows[0].planned, rows[0].demand_veh_h, rows[0].duration_s, rows[0].seed), (None, None, None, None));
    assert_eq!(rows[0].served(), None);
    assert_eq!(rows[0].served, None);
}

/// Runs `sim-harness baselines --duration 60 --demand DEMAND` into a fresh folder; returns its stdout and rows.
fn baselines_cli(demand: &str) -> (String, Vec<BaselineResult>) {
    let out = work_dir(&format!("cli-{demand}"));
    let (code, text) =
        harness(&["baselines", "--duration", "60", "--demand", demand, "--seed", "3", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    let json = std::fs::read_to_string(out.join("baselines.json")).expect("baselines.json written");
    let rows: Vec<BaselineResult> = serde_json::from_str(&json).expect("baselines.json reads back");
    let _ = std::fs::remove_dir_all(&out);
    (text, rows)
}

#[test]
fn baselines_command_runs_at_the_demand_asked_for() {
    let (text_1200, rows_1200) = baselines_cli("1200");
    let (text_2400, rows_2400) = baselines_cli("2400");
    let names: Vec<&str> = rows_1200.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["priority", "allway_stop", "traffic_light_actuated", "fcfs", "shield_full_throttle"]);
    for (text, rows, demand) in [(&text_1200, &rows_1200, 1200.0), (&text_2400, &rows_2400, 2400.0)] {
        assert!(
            text.contains(" served ")
                && text.contains(" queued (wait) ")
                && text.contains(&format!("{demand} veh/h, 60 s, seed 3")),
            "{text}"
        );
        for r in rows {
            assert_eq!((r.demand_veh_h, r.duration_s, r.seed), (Some(demand), Some(60.0), Some(3)), "{r:?}");
            assert!(r.planned.unwrap() >= r.trips, "{r:?}");
            // Served demand in full, for SUMO's controllers (from its trip records, checked against its own
            // statistics by the harness) and for the RSU's alike.
            let served = r.served.expect("served demand recorded");
            assert_eq!(served.arrived, r.trips, "{r:?}");
            assert!(served.offered <= r.planned.unwrap() && served.departed <= served.offered, "{r:?}");
            assert_eq!(served.offered, served.departed + served.waiting_to_enter, "{r:?}");
        }
        // Every baseline was offered the same vehicles.
        assert!(rows.iter().all(|r| r.planned == rows[0].planned), "{rows:?}");
    }
    let (low, high) = (rows_1200[0].planned.unwrap(), rows_2400[0].planned.unwrap());
    let ratio = high as f64 / low as f64;
    assert!(low > 10 && (1.6..2.5).contains(&ratio), "{high} planned at 2400 veh/h, {low} at 1200");
    let full = rows_1200.iter().find(|r| r.name == "shield_full_throttle").unwrap();
    assert_eq!(full.collisions, 0, "{full:?}");
    assert!(full.trips > 0, "{full:?}");
}
