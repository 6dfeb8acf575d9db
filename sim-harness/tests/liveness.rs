//! The RSU's liveness fallback in real SUMO: adversarial policies (`rsu_runtime::adversarial`) at the paper's
//! 1200 veh/h with the shield on neither collide nor stall, and serve the demand.
//!
//! "Served" here: of the vehicles planned to depart at least [`END_MARGIN_S`] before the run ends (so that
//! they had the time a trip takes even on a free road), the share that finished its trip. The 1800 s figures,
//! at 1200 and 2400 veh/h, come from `sim-harness run --adversary NAME` (docs/liveness.md).

mod common;

use rsu_runtime::adversarial::{Adversary, OmegaFlip};
use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor, Policy};
use sim_harness::closed_loop::{Coupling, LoopConfig, RunResult, run};
use sim_harness::scenario::{ScenarioSpec, plan};

/// Simulated seconds of each run.
const DURATION_S: f64 = 300.0;
/// Vehicles planned later than this before the end are not counted as offered, s.
const END_MARGIN_S: f64 = 60.0;

fn config(name: &str) -> LoopConfig {
    let work_dir = std::env::temp_dir().join(format!("rsu-liveness-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work_dir);
    LoopConfig {
        spec: ScenarioSpec::paper().with_duration_s(DURATION_S),
        seed: 11,
        omega: 0.5,
        shield: true,
        work_dir,
        gui: false,
        coupling: Coupling::Traci,
        liveness: true,
    }
}

/// Runs `policy`, checks 0 collisions, no stall and ≥ 95 % served; returns the result.
fn served_by<P: Policy<N_MAX, E_MAX>>(name: &str, policy: P) -> RunResult {
    let config = config(name);
    let result = run(&config, policy).expect("closed loop runs");
    let planned = plan(&config.spec, config.seed).unwrap();
    let cutoff = DURATION_S - END_MARGIN_S;
    let offered = planned.iter().filter(|v| v.depart_s() <= cutoff).count();
    let served = result.trips.iter().filter(|t| t.planned_depart_s <= cutoff).count();
    let share = served as f64 / offered as f64;
    eprintln!(
        "{name}: {} planned, {} departed, {} trips; {served} of {offered} offered by t = {cutoff} s served ({:.1} %); \
         {} fallback entries, {} junction stalls, {} fallback vehicle-steps",
        result.planned,
        result.departed,
        result.trips.len(),
        100.0 * share,
        result.liveness_entries,
        result.liveness_junction_stalls,
        result.liveness_vehicle_steps,
    );
    assert_eq!(result.collisions, 0, "{name}: collisions");
    assert_eq!(result.stalled_at_s, None, "{name}: stalled");
    assert!(share >= 0.95, "{name}: only {served} of {offered} served");
    assert!(result.liveness);
    let _ = std::fs::remove_dir_all(&config.work_dir);
    result
}

#[test]
fn a_policy_that_always_brakes_is_overridden_and_the_demand_served() {
    let result = served_by("brake", Adversary::brake());
    // Every trip needed the fallback: the policy never moves anybody.
    assert!(result.liveness_entries >= result.trips.len() as u64, "{} entries", result.liveness_entries);
}

#[test]
fn a_policy_that_always_holds_its_speed_is_served() {
    let result = served_by("hold", Adversary::hold());
    assert!(result.liveness_entries > 0, "the shield's braking leaves some vehicles at rest for good");
}

#[test]
fn the_shipped_actor_flipped_from_omega_one_half_is_served() {
    served_by("omega-flip", OmegaFlip::new(NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view())));
}

/// `run --adversary` and `--liveness` through the binary: the model file's loader (native) under the flip, and
/// the counters in run.json.
#[test]
fn run_json_counts_the_fallback_and_says_which_adversary_ran() {
    let dir = std::env::temp_dir().join(format!("rsu-liveness-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let read = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join(name).join("run.json")).unwrap()).unwrap()
    };
    for (name, args) in [
        ("brake", &["--adversary", "brake"][..]),
        ("brake-off", &["--adversary", "brake", "--liveness", "off"][..]),
        ("flip", &["--adversary", "omega-flip", "--omega", "0.7"][..]),
    ] {
        let out = dir.join(name);
        let mut all = vec!["run", "--duration", "60", "--seed", "11", "--out", out.to_str().unwrap()];
        all.extend_from_slice(args);
        let (code, text) = common::harness(&all);
        assert_eq!(code, 0, "{name}: {text}");
    }
    let (on, off, flip) = (read("brake"), read("brake-off"), read("flip"));
    assert_eq!(on["adversary"], "brake");
    assert_eq!(on["liveness"]["enabled"], true);
    assert!(on["liveness"]["fallback_entries"].as_u64().unwrap() > 0, "{on}");
    assert!(on["trips"].as_u64().unwrap() > 0, "{on}");
    assert!(on["planned"].as_u64().unwrap() >= on["departed"].as_u64().unwrap());
    assert_eq!(off["liveness"]["enabled"], false);
    assert_eq!(off["liveness"]["fallback_entries"], 0);
    assert_eq!(off["trips"], 0, "always braking, nobody arrives without the fallback");
    assert_eq!(flip["adversary"], "omega-flip");
    assert_eq!(flip["collisions"], 0);
    // The run's settings, enough to rebuild its command: the model by path and digest, what the model is, the
    // scenario, demand, seed, duration, ω, the guards, backend, coupling and harness.
    let config = &flip["config"];
    assert!(config["model"].as_str().unwrap().contains("pareto.onnx (sha256 "), "{config}");
    assert!(config["model_source"].as_str().unwrap().starts_with("train:paper:"), "{config}");
    assert_eq!((config["scenario"].as_str(), config["seed"].as_u64()), (Some("paper"), Some(11)), "{config}");
    assert_eq!((config["duration_s"].as_f64(), config["demand_veh_h"].as_f64()), (Some(60.0), Some(1200.0)));
    assert!((config["omega"].as_f64().unwrap() - 0.7).abs() < 1e-6 && config["adversary"] == "omega-flip");
    assert_eq!((config["shield"].as_bool(), config["liveness"].as_bool()), (Some(true), Some(true)));
    assert_eq!((config["backend"].as_str(), config["coupling"].as_str()), (Some("native"), Some("traci")));
    assert!(config["harness"].as_str().unwrap().starts_with("sim-harness "), "{config}");
    assert_eq!(off["config"]["liveness"], false);
    // trips.csv names each trip's movement: origin and destination arm and the turn between them.
    let trips = std::fs::read_to_string(dir.join("brake").join("trips.csv")).unwrap();
    let mut lines = trips.lines();
    assert_eq!(
        lines.next(),
        Some("vehicle,petrol,origin,destination,turn,planned_depart_s,arrival_s,travel_time_s,co2_mg")
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len() as u64, on["trips"].as_u64().unwrap());
    for row in &rows {
        let (origin, destination, turn) = (row[2], row[3], row[4]);
        let arms = "SENW";
        let (o, d) = (arms.find(origin).unwrap(), arms.find(destination).unwrap());
        let expected = ["right", "straight", "left"][(d + 4 - o - 1) % 4];
        assert_eq!(turn, expected, "{row:?}");
    }
    // movements.csv: one row per movement with trips, the same trips in all.
    let movements = std::fs::read_to_string(dir.join("brake").join("movements.csv")).unwrap();
    let per_movement: Vec<Vec<&str>> = movements.lines().skip(1).map(|l| l.split(',').collect()).collect();
    assert!(!per_movement.is_empty() && per_movement.len() <= 12, "{movements}");
    let counted: usize = per_movement.iter().map(|row| row[3].parse::<usize>().unwrap()).sum();
    assert_eq!(counted, rows.len(), "{movements}");
    // An always-braking junction without the fallback leaves its queue waiting to enter, counted as such.
    assert!(off["served"]["waiting_to_enter"].as_u64().unwrap() > 0, "{off}");
    assert!(off["mean_waiting_delay_s"].as_f64().unwrap() > 0.0, "{off}");
    let _ = std::fs::remove_dir_all(&dir);
}
