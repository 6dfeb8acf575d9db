//! The libsumo coupling (feature `libsumo`) against the TraCI one: the same SUMO, the same files, so the same
//! traffic, step for step and trip for trip; and its failures come back as errors.
#![cfg(feature = "libsumo")]

use std::path::PathBuf;
use std::sync::Mutex;

use rsu_runtime::graph::N_MAX;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use sim_harness::closed_loop::{Coupling, LoopConfig, RunResult, run};
use sim_harness::eval::{EvalConfig, EvalScenario, run_eval};
use sim_harness::libsumo::Libsumo;
use sim_harness::scenario::ScenarioSpec;

/// libsumo allows one simulation per process: the tests of this file take turns.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn work_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rsu-libsumo-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn config(name: &str, shield: bool, duration_s: f64, coupling: Coupling) -> LoopConfig {
    LoopConfig {
        spec: ScenarioSpec::paper().with_duration_s(duration_s),
        seed: 5,
        omega: 0.5,
        shield,
        work_dir: work_dir(name),
        gui: false,
        coupling,
    }
}

fn run_with(config: &LoopConfig) -> RunResult {
    let result = run(config, NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view())).expect("closed loop runs");
    let _ = std::fs::remove_dir_all(&config.work_dir);
    result
}

/// Everything a run measured about the traffic (not the machine: decision times and wall time are left out).
fn traffic(result: &RunResult) -> (String, String, String, String) {
    let steps: Vec<_> = result
        .step_records
        .iter()
        .map(|s| {
            let mut s = s.clone();
            s.decision_us = 0.0;
            s
        })
        .collect();
    let counters = (
        result.steps,
        result.collisions,
        result.departed,
        result.reports_accepted,
        result.reports_implausible,
        result.advised,
        result.substituted,
        result.deferred,
        result.local_planning,
    );
    (
        format!("{:?}", result.trips),
        format!("{steps:?}"),
        format!("{:?}", result.collision_forensics),
        format!("{counters:?}"),
    )
}

#[test]
fn both_couplings_give_the_same_traffic() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // Shield on (advice, local planning), and shield off so that vehicles collide (colliding ids, collision
    // records, vehicles removed by SUMO).
    for (shield, duration_s) in [(true, 120.0), (false, 300.0)] {
        let traci = run_with(&config("traci", shield, duration_s, Coupling::Traci));
        let libsumo = run_with(&config("libsumo", shield, duration_s, Coupling::Libsumo));
        assert!(!traci.trips.is_empty() && traci.advised > 0);
        if !shield {
            assert!(traci.collisions > 0, "the unshielded run should collide to test the collision path");
        }
        let (a, b) = (traffic(&traci), traffic(&libsumo));
        assert!(a.0 == b.0, "trips differ (shield {shield})");
        assert!(a.1 == b.1, "step records differ (shield {shield})");
        assert!(a.2 == b.2, "collision forensics differ (shield {shield})");
        assert_eq!(a.3, b.3, "counters differ (shield {shield})");
    }
}

#[test]
fn one_simulation_per_process_and_errors_not_panics() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // A configuration SUMO cannot load is an error naming the start.
    let missing = std::env::temp_dir().join("rsu-libsumo-no-such-config.sumocfg");
    let error = Libsumo::start(&["-c".as_ref(), missing.as_os_str()]).unwrap_err();
    assert!(error.contains("starting SUMO"), "{error}");

    // A second simulation while one is open is refused, and allowed again once it is closed.
    let config = config("twice", true, 10.0, Coupling::Libsumo);
    let files = sim_harness::scenario::write(&config.spec, config.seed, &config.work_dir).expect("scenario files");
    let options = ["-c".as_ref(), files.config.as_os_str(), "--no-step-log".as_ref(), "true".as_ref()];
    let mut first = Libsumo::start::<&std::ffi::OsStr>(&options).expect("libsumo starts");
    let refused = Libsumo::start::<&std::ffi::OsStr>(&options).unwrap_err();
    assert!(refused.contains("one simulation per process"), "{refused}");
    let step = first.step().expect("a step");
    assert!((step.time - 0.1).abs() < 1e-9, "time after one step {}", step.time);
    // An unknown vehicle is SUMO's error, returned.
    let unknown = first.set_speed("no-such-vehicle", 3.0).unwrap_err();
    assert!(unknown.contains("setSpeed") && unknown.contains("no-such-vehicle"), "{unknown}");
    first.close().expect("closes");
    let second = Libsumo::start::<&std::ffi::OsStr>(&options).expect("starts again after the close");
    second.close().expect("closes");
    let _ = std::fs::remove_dir_all(&config.work_dir);
}

#[test]
fn eval_on_libsumo_reports_what_eval_on_traci_does() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let config = |name: &str, coupling: Coupling| EvalConfig {
        scenario: EvalScenario::Reference,
        omegas: 3,
        episodes: 2,
        duration_s: 30.0,
        demand_veh_h: sim_harness::scenario::PAPER_VEHICLES_PER_HOUR,
        seed: 4,
        backend: "native".into(),
        model: "embedded".into(),
        shield: false,
        // Two jobs asked for: libsumo runs them one at a time instead of failing on the second SUMO.
        jobs: 2,
        out_dir: work_dir(name),
        keep: false,
        gui: false,
        coupling,
    };
    let policy = || Ok(NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view()));
    let (traci, libsumo) = (config("eval-traci", Coupling::Traci), config("eval-libsumo", Coupling::Libsumo));
    let a = run_eval(&traci, policy).expect("eval over TraCI");
    let b = run_eval(&libsumo, policy).expect("eval on libsumo");
    assert_eq!(a.jobs_run, 6);
    assert_eq!(b.jobs_run, 6);
    assert!(format!("{:?}", a.records) == format!("{:?}", b.records), "per-ω records differ");
    assert!(format!("{:?}", a.fronts) == format!("{:?}", b.fronts), "fronts differ");
    for dir in [&traci.out_dir, &libsumo.out_dir] {
        let _ = std::fs::remove_dir_all(dir);
    }
}
