//! `sim-harness serve --stdio` end to end: the built binary, real SUMO, the protocol of `PROTOCOL.md`.

use std::time::Instant;

use sim_harness::serve::{Request, Response, ScenarioName, VERSION};

#[path = "common/serve_client.rs"]
mod serve_client;
use serve_client::Client;

fn assert_error(response: Response) -> String {
    match response {
        Response::Error { message } => message,
        other => panic!("expected an Error, got {other:?}"),
    }
}

fn assert_ready(response: Response) {
    match response {
        Response::Ready { version, n_max, relations, node_features, edge_features, a_min, a_max, dt_s } => {
            assert_eq!((version, n_max, relations, node_features, edge_features), (VERSION, 32, 8, 4, 2));
            assert_eq!((a_min, a_max, dt_s), (-5.0, 5.0, 0.1));
        }
        other => panic!("expected Ready, got {other:?}"),
    }
}

fn check_observation(o: &sim_harness::closed_loop::Observation, omega: f32) {
    let n = o.vehicles.len();
    assert!(n <= 32);
    assert_eq!(o.node_features.len(), n, "one feature row per slot");
    assert_eq!(o.omega, omega);
    let mut ids = o.vehicles.clone();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), n, "a vehicle in two slots");
    assert!(o.node_features.iter().flatten().all(|x| x.is_finite()));
    for &(source, target, relation, features) in &o.edges {
        assert!((source as usize) < n && (target as usize) < n, "edge {source} → {target} outside {n} slots");
        assert_ne!(source, target, "self-loop");
        assert!(relation < 8);
        assert!(features.iter().all(|x| x.is_finite()));
    }
}

#[test]
fn serves_an_episode_and_survives_garbage() {
    let mut client = Client::spawn(&[]);
    assert_ready(client.call(&Request::Hello { version: VERSION }));
    assert!(assert_error(client.call(&Request::Hello { version: 99 })).contains("version"));
    assert!(assert_error(client.call(&Request::Step { actions: vec![] })).contains("Reset"));
    let bad = Request::Reset { scenario: ScenarioName::Paper, seed: 1, omega: 1.5, duration_s: 30.0, shield: true };
    assert!(assert_error(client.call(&bad)).contains("omega"));

    let omega = 0.5;
    let reset = Request::Reset { scenario: ScenarioName::Paper, seed: 1, omega, duration_s: 30.0, shield: true };
    let mut observation = match client.call(&reset) {
        Response::Observation(o) => o,
        other => panic!("expected an Observation, got {other:?}"),
    };
    check_observation(&observation, omega);
    let started = Instant::now();
    let (mut steps, mut max_vehicles, mut advised, mut arrivals) = (0usize, 0usize, 0u32, 0u32);
    loop {
        // Every vehicle of the observation is told to hold its speed; every 10th step none is (local planning).
        let actions: Vec<(u32, f32)> =
            if steps % 10 == 9 { vec![] } else { observation.vehicles.iter().map(|&v| (v, 0.0)).collect() };
        let transition = match client.call(&Request::Step { actions: actions.clone() }) {
            Response::Transition(t) => t,
            other => panic!("expected a Transition, got {other:?}"),
        };
        steps += 1;
        assert!(transition.reward.iter().all(|r| r.is_finite()), "reward {:?}", transition.reward);
        assert!(transition.reward[1] <= 0.0 && transition.reward[2] <= 0.0);
        assert!(!transition.terminated);
        let info = transition.info;
        assert!(info.advised as usize <= actions.len());
        if actions.is_empty() {
            assert_eq!(info.advised, 0);
        }
        advised += info.advised;
        arrivals += info.arrivals;
        assert!((transition.observation.time_s - observation.time_s - 0.1).abs() < 1e-6);
        observation = transition.observation;
        check_observation(&observation, omega);
        max_vehicles = max_vehicles.max(observation.vehicles.len());
        if transition.truncated {
            break;
        }
        assert!(steps < 400, "never truncated");
    }
    let elapsed = started.elapsed().as_secs_f64();
    eprintln!("serve: {steps} steps in {elapsed:.2} s = {:.0} steps/s over the protocol", steps as f64 / elapsed);
    // Reset ran SUMO's first step; 30 s are 300 steps.
    assert_eq!(steps, 299);
    assert!((observation.time_s - 30.0).abs() < 1e-6);
    assert!(max_vehicles > 0 && advised > 0, "no vehicle was ever controlled");
    assert!(arrivals > 0, "no trip completed in 30 s");
    assert!(assert_error(client.call(&Request::Step { actions: vec![] })).contains("over"));

    // Malformed frames: an unknown variant, a truncated value, trailing bytes, an empty frame.
    for payload in [vec![0x63], vec![0x00], [postcard::to_stdvec(&Request::Close).unwrap(), vec![0]].concat(), vec![]] {
        client.send_frame(&payload);
        assert!(assert_error(client.receive()).contains("malformed"), "payload {payload:?}");
    }
    assert_ready(client.call(&Request::Hello { version: VERSION }));

    // A second episode on the same server, then Close.
    let reset =
        Request::Reset { scenario: ScenarioName::Reference, seed: 2, omega: 0.2, duration_s: 0.0, shield: false };
    match client.call(&reset) {
        Response::Observation(o) => check_observation(&o, 0.2),
        other => panic!("expected an Observation, got {other:?}"),
    }
    match client.call(&Request::Step { actions: vec![] }) {
        Response::Transition(t) => check_observation(&t.observation, 0.2),
        other => panic!("expected a Transition, got {other:?}"),
    }
    client.send(&Request::Close);
    assert_eq!(client.wait(), Some(0));
}

#[test]
fn end_of_input_exits_cleanly() {
    let mut client = Client::spawn(&[]);
    assert_ready(client.call(&Request::Hello { version: VERSION }));
    assert_eq!(client.wait(), Some(0));
}

#[test]
fn an_impossible_frame_length_is_answered_then_ends_the_session() {
    let mut client = Client::spawn(&[]);
    client.send_raw(&[0xde, 0xad, 0xbe, 0xef]);
    assert!(assert_error(client.receive()).contains("exceeds"));
    assert_eq!(client.wait(), Some(1));
}
