//! The closed loop against real SUMO: what the harness measures agrees with SUMO's own tripinfo and statistic
//! outputs.

use std::collections::HashMap;
use std::path::PathBuf;

use rsu_runtime::graph::N_MAX;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use sim_harness::closed_loop::RunResult;
use sim_harness::closed_loop::{Coupling, LoopConfig, run};
use sim_harness::scenario::{STATISTICS_FILE, ScenarioSpec, read_statistics, read_tripinfos};

fn work_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rsu-closed-loop-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// The loop's served demand is SUMO's: the vehicles it counts as entered and as queued to enter are the ones
/// SUMO's statistic output counts, and its arrivals are its finished trips.
fn assert_served_as_sumo_counts(result: &RunResult) {
    let statistics = result.tripinfo.with_file_name(STATISTICS_FILE);
    let sumo = read_statistics(&statistics).expect("statistic output written");
    let served = result.served;
    assert_eq!((served.departed, served.waiting_to_enter), (sumo.inserted, sumo.waiting), "{served:?} vs {sumo:?}");
    assert_eq!(served.departed, result.departed);
    assert_eq!(served.arrived, result.trips.len());
    assert_eq!(served.offered, served.departed + served.waiting_to_enter);
}

/// CO₂ of one 0.1 s step at 30 g/s, mg: a petrol car at full throttle at the speed limit (1.5 t × 5 m/s² ×
/// 13.9 m/s ≈ 100 kW), the most a policy that accelerates hard out of the junction makes it emit.
const ONE_STEP_AT_FULL_THROTTLE_MG: f64 = 3000.0;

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
        coupling: Coupling::Traci,
        liveness: true,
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
        // SUMO integrates the same per-step rates; allow 1 % and one 0.1 s step at full throttle for the
        // insertion or arrival step that one side counts and the other does not.
        assert!(
            (trip.co2_mg - co2).abs() <= 0.01 * co2.max(1.0) + ONE_STEP_AT_FULL_THROTTLE_MG,
            "{}: CO2 {} vs SUMO {}",
            trip.vehicle,
            trip.co2_mg,
            co2
        );
    }
    let collided = tripinfo.iter().filter(|t| t.vaporized.contains("collision")).count();
    assert_eq!(result.collisions * 2, collided, "collision events vs vehicles SUMO removed");
    assert_served_as_sumo_counts(&result);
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
        coupling: Coupling::Traci,
        liveness: true,
    };
    let result = run(&config, NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view())).expect("closed loop runs");
    assert!(!result.shield);
    assert!(result.step_records.iter().all(|s| s.reward.efficiency.is_finite() && s.reward.environment <= 0.0));
    let _ = std::fs::remove_dir_all(dir);
}

/// Full throttle for every vehicle: with the shield off, the reference's four cars collide in the junction.
struct FullThrottle;

impl<const N: usize, const E: usize> rsu_runtime::model::Policy<N, E> for FullThrottle {
    type Error = core::convert::Infallible;
    fn infer(&mut self, _: &rsu_runtime::graph::Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        *out = [5.0; N];
        Ok(())
    }
    fn bounds(&self) -> (f32, f32) {
        (-5.0, 5.0)
    }
}

#[test]
fn a_collision_ends_a_reference_episode_and_a_learners_episode() {
    use sim_harness::closed_loop::{Env, Prepared};
    let mut crashed = 0;
    for seed in 1..=6u64 {
        let dir = work_dir(&format!("crash-{seed}"));
        let config = LoopConfig {
            spec: ScenarioSpec::reference(),
            seed,
            omega: 1.0,
            shield: false,
            work_dir: dir.clone(),
            gui: false,
            coupling: Coupling::Traci,
            liveness: true,
        };
        let result = run(&config, FullThrottle).expect("closed loop runs");
        if result.collisions > 0 {
            crashed += 1;
            // The run stopped at the step of its first collision: one crash per crashed episode.
            assert_eq!(result.collisions, result.step_records.last().unwrap().collisions, "seed {seed}");
            assert!(result.steps < 1000, "seed {seed}: ran on for {} steps after a crash", result.steps);
            assert_eq!(result.step_records.len(), result.steps);
        }
        // The learner's environment: the transition with the collision is the terminal one.
        let prepared = Prepared::new(&config).unwrap();
        let (mut env, mut observation) = Env::reset(&prepared, &config, -5.0, 5.0).unwrap();
        let mut saw_collision = false;
        loop {
            let actions: Vec<(u32, f32)> = observation.vehicles.iter().map(|&id| (id, 5.0)).collect();
            let transition = env.step(&actions).unwrap();
            if transition.info.collisions > 0 {
                saw_collision = true;
                assert!(transition.terminated, "seed {seed}: a collision did not end the episode");
                assert_eq!(transition.reward[2], -10.0);
            }
            if transition.terminated || transition.truncated {
                break;
            }
            observation = transition.observation;
        }
        assert!(env.done() && env.step(&[]).is_err(), "seed {seed}: stepping past the end");
        assert_eq!(saw_collision, result.collisions > 0, "seed {seed}: run and env disagree");
        let _ = std::fs::remove_dir_all(dir);
    }
    assert!(crashed >= 2, "full throttle crashed only {crashed} of 6 reference episodes: the test shows nothing");
}

/// Full braking for every vehicle: the shield passes it (braking is always safe), so everybody parks.
struct FullBrake;

impl<const N: usize, const E: usize> rsu_runtime::model::Policy<N, E> for FullBrake {
    type Error = core::convert::Infallible;
    fn infer(&mut self, _: &rsu_runtime::graph::Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        *out = [-5.0; N];
        Ok(())
    }
    fn bounds(&self) -> (f32, f32) {
        (-5.0, 5.0)
    }
}

#[test]
fn a_run_in_which_no_trip_finishes_is_reported_as_stalled_with_every_vehicle_in_it() {
    use sim_harness::closed_loop::STALL_AFTER_S;
    // The liveness fallback off: it exists to end such stalls (tests/liveness.rs), this test is of the report.
    let config = |name: &str, liveness: bool| LoopConfig {
        spec: ScenarioSpec::paper().with_duration_s(200.0),
        seed: 2,
        omega: 0.5,
        shield: true,
        work_dir: work_dir(name),
        gui: false,
        coupling: Coupling::Traci,
        liveness,
    };
    let parked = config("stall", false);
    let result = run(&parked, FullBrake).expect("closed loop runs");
    assert!(result.trips.is_empty(), "{} trips finished at full braking", result.trips.len());
    // The queue that never entered is counted, with its wait: the arms filled and SUMO could insert no more.
    assert_served_as_sumo_counts(&result);
    assert!(result.served.waiting_to_enter >= 5, "{:?}", result.served);
    assert!(result.served.mean_waiting_delay_s().is_some_and(|w| w > 10.0), "{:?}", result.served);
    assert_eq!(result.served.served_fraction(), Some(0.0));
    let stalled_at = result.stalled_at_s.expect("a run where nobody arrives is a stall");
    assert!((STALL_AFTER_S..STALL_AFTER_S + 30.0).contains(&stalled_at), "stalled at {stalled_at} s");
    // Every vehicle in the network is in the forensics, standing, with the advice it got at that time.
    let vehicles = result.step_records.iter().find(|s| s.time_s >= stalled_at - 0.05).unwrap().vehicles;
    assert!(vehicles >= 5, "only {vehicles} vehicles in the network");
    assert_eq!(result.stall_forensics.len(), vehicles);
    assert!(result.stall_forensics.iter().all(|c| c.speed_mps < 0.1 && (c.time_s - stalled_at).abs() < 0.25));
    // The history shows the stall forming: every decision since the network was last empty (more than
    // STALL_AFTER_S before), oldest first, ending with the last decision's records.
    let history = &result.stall_history;
    assert!(history.windows(2).all(|w| w[0].time_s <= w[1].time_s), "history out of order");
    let first = history.first().expect("a stall has a history").time_s;
    assert!(stalled_at - first > STALL_AFTER_S - 10.0, "history starts at {first} s, stall at {stalled_at} s");
    let last_decision = &history[history.len() - result.stall_forensics.len()..];
    assert!(
        last_decision.iter().zip(&result.stall_forensics).all(|(a, b)| a.vehicle == b.vehicle && a.time_s == b.time_s)
    );
    // The same demand under the shipped policy flows: no stall.
    let flowing = config("no-stall", true);
    let result = run(&flowing, NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view())).expect("closed loop runs");
    assert!(!result.trips.is_empty());
    assert_eq!(result.stalled_at_s, None);
    assert!(result.stall_forensics.is_empty() && result.stall_history.is_empty());
    for c in [parked, flowing] {
        let _ = std::fs::remove_dir_all(c.work_dir);
    }
}
