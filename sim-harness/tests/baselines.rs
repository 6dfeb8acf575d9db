//! The baselines against real SUMO, and the FCFS reservation logic on its own.

use std::path::PathBuf;

use rsu_runtime::graph::{E_MAX, Graph, N_MAX, Vehicle};
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::message::Powertrain;
use rsu_runtime::model::Policy;
use sim_harness::baselines::{FcfsPolicy, run_fcfs_baseline, run_sumo_baseline};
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
