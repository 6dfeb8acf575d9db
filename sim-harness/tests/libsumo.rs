//! The libsumo coupling (feature `libsumo`) against the TraCI one: the same SUMO, the same files, so the same
//! traffic, step for step and trip for trip. (libsumo's own checks, its errors and the stdout diversion, are
//! sumo-traci's `tests/libsumo.rs`.)
#![cfg(feature = "libsumo")]

use std::path::PathBuf;
use std::sync::Mutex;

use rsu_runtime::graph::N_MAX;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use sim_harness::closed_loop::{Coupling, LoopConfig, RunResult, run};
use sim_harness::eval::{EvalConfig, EvalScenario, run_eval};
use sim_harness::scenario::ScenarioSpec;
use sim_harness::serve::{Request, Response, ScenarioName, VERSION};

#[path = "common/serve_client.rs"]
mod serve_client;
use serve_client::Client;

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
        liveness: true,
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
        model_source: None,
        harness: None,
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

/// Every response of one paper-scenario episode served by `serve --sumo <coupling>` to a learner that asks every
/// vehicle for +1 m/s² (shield on), each as its debug text.
fn served_episode(coupling: &str) -> Vec<String> {
    let mut client = Client::spawn(&["--sumo", coupling]);
    let mut responses = vec![format!("{:?}", client.call(&Request::Hello { version: VERSION }))];
    let reset = Request::Reset { scenario: ScenarioName::Paper, seed: 3, omega: 0.4, duration_s: 20.0, shield: true };
    let mut observation = match client.call(&reset) {
        Response::Observation(o) => o,
        other => panic!("{coupling}: expected an Observation, got {other:?}"),
    };
    responses.push(format!("{observation:?}"));
    loop {
        let actions = observation.vehicles.iter().map(|&v| (v, 1.0)).collect();
        let transition = match client.call(&Request::Step { actions }) {
            Response::Transition(t) => t,
            other => panic!("{coupling}: expected a Transition, got {other:?}"),
        };
        responses.push(format!("{transition:?}"));
        if transition.terminated || transition.truncated {
            break;
        }
        observation = transition.observation;
    }
    client.send(&Request::Close);
    assert_eq!(client.wait(), Some(0), "{coupling}: the server's exit code");
    responses
}

/// `serve --sumo libsumo` runs SUMO inside the server, its stdout diverted away from the frames, and serves the
/// very episode the TraCI server does: every response equal, observation for observation.
#[test]
fn libsumo_serve_gives_the_traci_servers_episode() {
    let traci = served_episode("traci");
    let libsumo = served_episode("libsumo");
    assert!(traci.len() > 100, "only {} responses", traci.len());
    assert_eq!(traci.len(), libsumo.len(), "episode lengths");
    for (i, (t, l)) in traci.iter().zip(&libsumo).enumerate() {
        assert_eq!(t, l, "response {i}");
    }
}
