//! The closed loop against real SUMO: what the harness measures agrees with SUMO's own tripinfo output.

use std::collections::HashMap;
use std::path::PathBuf;

use rsu_runtime::graph::N_MAX;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use sim_harness::closed_loop::{LoopConfig, run};
use sim_harness::scenario::{ScenarioSpec, read_tripinfos};

fn work_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rsu-closed-loop-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn closed_loop_agrees_with_sumo_tripinfo() {
    let dir = work_dir("tripinfo");
    let config = LoopConfig {
        spec: ScenarioSpec::paper().with_duration_s(120.0),
        seed: 7,
        omega: 0.5,
        shield: true,
        work_dir: dir.clone(),
        gui: false,
    };
    let result = run(&config, NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view())).expect("closed loop runs");
    assert_eq!(result.steps, 1200);
    assert!(result.step_records.iter().any(|s| s.advised > 0), "the RSU never advised anything");
    // Every report went through the real authentication: signed with the vehicle's key, verified by the RSU.
    assert_eq!(result.auth_failures, 0);
    assert!(result.reports_accepted > 1000, "{} reports accepted", result.reports_accepted);
    eprintln!("reports accepted {}, refused as implausible {}", result.reports_accepted, result.reports_implausible);
    let tripinfo = read_tripinfos(&result.tripinfo).expect("tripinfo written");
    let sumo: HashMap<&str, _> = tripinfo.iter().filter(|t| t.arrived()).map(|t| (t.id.as_str(), t)).collect();
    assert!(!result.trips.is_empty());
    assert_eq!(result.trips.len(), sumo.len(), "arrivals differ from SUMO's");
    for trip in &result.trips {
        let t = sumo[trip.vehicle.as_str()];
        assert!(
            (trip.arrival_s - t.arrival_s).abs() < 1e-6,
            "{}: arrival {} vs {}",
            trip.vehicle,
            trip.arrival_s,
            t.arrival_s
        );
        assert!(
            (trip.travel_time_s() - t.travel_time_s()).abs() < 1e-6,
            "{}: travel time {} vs SUMO {}",
            trip.vehicle,
            trip.travel_time_s(),
            t.travel_time_s()
        );
        let co2 = t.co2_mg.expect("emissions device on");
        // SUMO integrates the same per-step rates; allow 1 % for the insertion and arrival steps.
        assert!(
            (trip.co2_mg - co2).abs() <= 0.01 * co2.max(1.0) + 1.0,
            "{}: CO2 {} vs SUMO {}",
            trip.vehicle,
            trip.co2_mg,
            co2
        );
    }
    let collided = tripinfo.iter().filter(|t| t.vaporized.contains("collision")).count();
    assert_eq!(result.collisions * 2, collided, "collision events vs vehicles SUMO removed");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn shield_off_is_reported_and_runs() {
    let dir = work_dir("shield-off");
    let config = LoopConfig {
        spec: ScenarioSpec::paper().with_duration_s(60.0),
        seed: 3,
        omega: 0.9,
        shield: false,
        work_dir: dir.clone(),
        gui: false,
    };
    let result = run(&config, NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view())).expect("closed loop runs");
    assert!(!result.shield);
    assert!(result.step_records.iter().all(|s| s.reward.efficiency.is_finite() && s.reward.environment <= 0.0));
    let _ = std::fs::remove_dir_all(dir);
}
