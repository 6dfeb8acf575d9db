//! The TraCI client against a real SUMO 1.28 (`eclipse-sumo==1.28.0` in `.venv`, or `SUMO_HOME`, or `PATH`).
//! Without SUMO these tests fail and say where they looked.
//!
//! Networks (`tests/fixtures/`): a four-arm priority junction (`junction.net.xml`, junction `C`, 100 m
//! approaches, 50 m exits, 13.89 m/s) and a straight 200 m road (`road.net.xml`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use sumo_traci::ids::{simulation, vehicle};
use sumo_traci::{LaunchConfig, SPEED_MODE_ALL_CHECKS_OFF, StepBatch, StepResult, Sumo, TraciError, VEHICLE_VARS};

/// A fresh temporary directory, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("sumo-traci-test-{}-{n}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    fn write(&self, name: &str, text: &str) -> PathBuf {
        let path = self.0.join(name);
        std::fs::write(&path, text).unwrap();
        path
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn fixture(name: &str) -> PathBuf {
    let net = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name);
    assert!(net.is_file(), "{} is missing", net.display());
    net
}

const STEP: f64 = 0.1;

/// Ballistic steps and collisions checked inside the junction too, reported (`warn`) but not removed.
fn config(net: &Path, routes: &Path) -> LaunchConfig {
    LaunchConfig::new().net_file(net).route_files(routes).step_length(STEP).seed(42).args([
        "--step-method.ballistic",
        "true",
        "--collision.check-junctions",
        "true",
        "--collision.mingap-factor",
        "0",
        "--collision.action",
        "warn",
    ])
}

fn launch(config: &LaunchConfig) -> Sumo {
    Sumo::launch(config).unwrap_or_else(|e| panic!("{e}"))
}

const TYPES: &str = r#"
    <vType id="car" sigma="0" speedFactor="1" speedDev="0"/>
    <vType id="ev" sigma="0" speedFactor="1" speedDev="0" emissionClass="Energy/unknown" mass="1830">
        <param key="has.battery.device" value="true"/>
    </vType>"#;

/// The junction with the given `<vehicle>` elements.
fn junction(dir: &Scratch, vehicles: &str) -> LaunchConfig {
    let routes = dir.write("test.rou.xml", &format!("<routes>{TYPES}\n{vehicles}\n</routes>\n"));
    config(&fixture("junction.net.xml"), &routes)
}

const SIM_VARS: [u8; 4] =
    [simulation::DEPARTED_IDS, simulation::ARRIVED_IDS, simulation::COLLIDING_VEHICLES_IDS, simulation::COLLISIONS];

fn step(sumo: &mut Sumo, batch: &mut StepBatch) -> StepResult {
    sumo.step(batch).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn version_time_and_step_length() {
    let dir = Scratch::new("version");
    let mut sumo =
        launch(&junction(&dir, r#"<vehicle id="a" type="car" depart="0"><route edges="S2C C2N"/></vehicle>"#));
    assert_eq!(sumo.version(), (22, "SUMO 1.28.0"));
    assert_eq!(sumo.get_version().unwrap(), (22, "SUMO 1.28.0".to_string()));
    assert!(sumo.pid().is_some());
    assert_eq!(sumo.time().unwrap(), 0.0);
    assert!((sumo.step_length().unwrap() - STEP).abs() < 1e-12);
    let s = sumo.simulation_step().unwrap();
    // getTime after a step is the end of that step.
    assert!((s.time - STEP).abs() < 1e-9, "{}", s.time);
    assert!((sumo.time().unwrap() - STEP).abs() < 1e-9);
    assert_eq!(sumo.vehicle_route("a").unwrap(), ["S2C", "C2N"]);
    let status = sumo.close().unwrap().expect("a launched SUMO has an exit status");
    assert!(status.success(), "{status}");
}

#[test]
fn subscriptions_report_every_vehicle_until_it_arrives() {
    let dir = Scratch::new("subscriptions");
    let vehicles = r#"
        <vehicle id="s" type="car" depart="0" departSpeed="max"><route edges="S2C C2N"/></vehicle>
        <vehicle id="e" type="ev" depart="1" departSpeed="max"><route edges="E2C C2W"/></vehicle>
        <vehicle id="n" type="car" depart="2.5" departSpeed="max"><route edges="N2C C2E"/></vehicle>
        <vehicle id="w" type="ev" depart="4" departSpeed="max"><route edges="W2C C2S"/></vehicle>"#;
    let mut sumo = launch(&junction(&dir, vehicles));
    let now = sumo.subscribe_junction_context("C", 1000.0, VEHICLE_VARS).unwrap();
    assert!(now.is_empty(), "{now:?}");
    let sim = sumo.subscribe_simulation(&SIM_VARS).unwrap();
    // The client's own subscription to the time is merged in.
    let vars: BTreeSet<u8> = sim.iter().map(|(var, _)| *var).collect();
    assert_eq!(vars, SIM_VARS.iter().copied().chain([simulation::TIME]).collect());
    // Vehicles loaded so far (SUMO reads the route file ahead in chunks) and not yet arrived.
    assert!(sumo.min_expected_number().unwrap() > 0);

    let mut batch = StepBatch::new();
    let mut departed = BTreeSet::new();
    let mut arrived = BTreeSet::new();
    let mut seen_on_s2c = false;
    let mut max_electricity: f64 = 0.0;
    let mut max_co2: f64 = 0.0;
    for _ in 0..400 {
        let s = step(&mut sumo, &mut batch);
        departed.extend(s.departed.iter().cloned());
        arrived.extend(s.arrived.iter().cloned());
        let in_network: BTreeSet<String> = departed.difference(&arrived).cloned().collect();
        let reported: BTreeSet<String> = s.vehicles.keys().cloned().collect();
        assert_eq!(reported, in_network, "t = {}", s.time);
        let ids: BTreeSet<String> = sumo.vehicle_ids().unwrap().into_iter().collect();
        assert_eq!(ids, in_network, "t = {}", s.time);
        assert!(s.colliding.is_empty() && s.collisions.is_empty(), "{:?}", s.collisions);
        for (id, v) in &s.vehicles {
            assert!(v.errors.is_empty() && v.other.is_empty(), "{id}: {v:?}");
            let speed = v.speed.unwrap();
            assert!((0.0..=13.9).contains(&speed), "{id}: speed {speed} at {}: {v:?}", s.time);
            assert!(v.acceleration.unwrap().is_finite());
            assert_eq!(v.length, Some(5.0), "{id}");
            let road = v.road_id.as_deref().unwrap();
            let lane = v.lane_id.as_deref().unwrap();
            assert!(road.starts_with(':') || lane == format!("{road}_0"), "{id}: {road} / {lane}");
            assert_eq!(v.route_id.as_deref().map(|r| r.starts_with("!")), Some(true), "{id}: {:?}", v.route_id);
            let (x, y) = v.position.unwrap();
            let pos = v.lane_position.unwrap();
            if road == "S2C" {
                // The S approach runs north at x = 1.6 from y = -107.2.
                seen_on_s2c = true;
                assert!((x - 1.6).abs() < 1e-6 && (y - (-107.2 + pos)).abs() < 1e-6, "{id}: ({x}, {y}) at {pos}");
                assert!(v.angle.unwrap().abs() < 1e-6, "{id}: angle {:?}", v.angle);
            }
            match v.type_id.as_deref().unwrap() {
                "car" => {
                    assert!(v.emission_class.as_deref().unwrap().starts_with("HBEFA"), "{:?}", v.emission_class);
                    // Zero while braking (fuel cut-off).
                    assert!(v.co2.unwrap() >= 0.0, "{id}: CO2 {:?}", v.co2);
                    max_co2 = max_co2.max(v.co2.unwrap());
                }
                "ev" => {
                    // SUMO 1.28 reports the class given as "Energy/unknown" as "Energy/default".
                    let class = v.emission_class.as_deref().unwrap();
                    assert!(class.starts_with("Energy/"), "{class}");
                    assert_eq!(v.co2, Some(0.0));
                    max_electricity = max_electricity.max(v.electricity.unwrap());
                }
                other => panic!("type {other}"),
            }
        }
        if arrived.len() == 4 {
            break;
        }
    }
    assert!(seen_on_s2c);
    assert!(max_electricity > 0.0, "EVs reported no electricity use");
    assert!(max_co2 > 1000.0, "petrol cars reported at most {max_co2} mg/s CO2");
    assert_eq!(arrived, ["e", "n", "s", "w"].iter().map(|s| s.to_string()).collect());
    assert_eq!(sumo.min_expected_number().unwrap(), 0);
}

/// A straight single-lane road of 200 m from node A to node B.
fn straight_road() -> PathBuf {
    fixture("road.net.xml")
}

#[test]
fn set_speed_under_speed_mode_32_is_obeyed_exactly() {
    let dir = Scratch::new("speed");
    let net = straight_road();
    let routes = dir.write(
        "road.rou.xml",
        &format!(r#"<routes>{TYPES}<vehicle id="v" type="car" depart="0" departSpeed="10"><route edges="AB"/></vehicle></routes>"#),
    );
    let mut sumo = launch(&config(&net, &routes));
    sumo.subscribe_junction_context("A", 1000.0, &[vehicle::SPEED, vehicle::ACCELERATION, vehicle::LANE_POSITION])
        .unwrap();
    sumo.subscribe_simulation(&SIM_VARS).unwrap();
    let mut batch = StepBatch::new();
    let first = step(&mut sumo, &mut batch);
    assert_eq!(first.departed, ["v"]);
    let v0 = first.vehicles["v"].speed.unwrap();

    // Jumps far beyond the vehicle's acceleration (2.6) and deceleration (4.5) limits.
    batch.set_speed_mode("v", SPEED_MODE_ALL_CHECKS_OFF).set_lane_change_mode("v", 0).set_speed("v", 5.0);
    let mut previous = v0;
    let mut pos = first.vehicles["v"].lane_position.unwrap();
    for target in [5.0, 5.0, 12.0, 3.0, 0.0, 7.5] {
        if batch.is_empty() {
            batch.set_speed("v", target);
        }
        let s = step(&mut sumo, &mut batch);
        let v = &s.vehicles["v"];
        assert!((v.speed.unwrap() - target).abs() < 1e-6, "target {target}, got {:?}", v.speed);
        let accel = (target - previous) / STEP;
        assert!((v.acceleration.unwrap() - accel).abs() < 1e-6, "accel {accel}, got {:?}", v.acceleration);
        // Ballistic update: x += (v_old + v_new) / 2 · Δt.
        let new_pos = v.lane_position.unwrap();
        assert!((new_pos - pos - (previous + target) / 2.0 * STEP).abs() < 1e-6, "{pos} → {new_pos}");
        pos = new_pos;
        previous = target;
    }
    // setSpeed persists without being repeated.
    for _ in 0..5 {
        let s = step(&mut sumo, &mut batch);
        assert!((s.vehicles["v"].speed.unwrap() - 7.5).abs() < 1e-6);
    }
    // Released, SUMO's model accelerates again towards the limit (at most 2.6 m/s² · 0.1 s a step).
    batch.release_speed("v");
    let s = step(&mut sumo, &mut batch);
    let speed = s.vehicles["v"].speed.unwrap();
    assert!(speed > 7.5 && speed <= 7.5 + 2.6 * STEP + 1e-9, "{speed}");
}

#[test]
fn a_batched_step_is_one_round_trip() {
    let dir = Scratch::new("batch");
    let vehicles: String = (0..4)
        .map(|i| {
            let route = ["S2C C2N", "E2C C2W", "N2C C2S", "W2C C2E"][i];
            format!(r#"<flow id="f{i}" type="car" begin="0" end="60" period="3" departSpeed="max"><route edges="{route}"/></flow>"#)
        })
        .collect();
    let mut sumo = launch(&junction(&dir, &vehicles));
    sumo.subscribe_junction_context("C", 1000.0, VEHICLE_VARS).unwrap();
    sumo.subscribe_simulation(&SIM_VARS).unwrap();
    let mut batch = StepBatch::new();
    let mut controlled = BTreeSet::new();
    let mut max_commands = 0;
    let mut max_vehicles = 0;
    let steps = 1000;
    let started = Instant::now();
    for _ in 0..steps {
        let before = sumo.io_stats();
        let queued = batch.len();
        let s = step(&mut sumo, &mut batch);
        let after = sumo.io_stats();
        assert_eq!(after.messages_sent - before.messages_sent, 1);
        assert_eq!(after.write_calls - before.write_calls, 1);
        assert_eq!(after.messages_received - before.messages_received, 1);
        max_commands = max_commands.max(queued);
        max_vehicles = max_vehicles.max(s.vehicles.len());
        for id in &s.arrived {
            controlled.remove(id);
        }
        // Every vehicle gets speed mode 32 once, then a speed command every step (a crude slow-down near the
        // junction keeps the crossing streams apart often enough; collisions are allowed here).
        for (id, v) in &s.vehicles {
            if controlled.insert(id.clone()) {
                batch.set_speed_mode(id, SPEED_MODE_ALL_CHECKS_OFF).set_lane_change_mode(id, 0);
            }
            let speed = v.speed.unwrap();
            batch.set_speed(id, (speed + 0.5 * STEP).min(13.0));
        }
    }
    let elapsed = started.elapsed();
    assert!(max_commands >= 4, "only {max_commands} commands in the largest batch");
    eprintln!(
        "{steps} batched steps in {elapsed:?}: {:.0} steps/s, {:.1} µs per step; up to {max_vehicles} vehicles and \
         {max_commands} commands per message; {:?}",
        steps as f64 / elapsed.as_secs_f64(),
        elapsed.as_secs_f64() * 1e6 / steps as f64,
        sumo.io_stats(),
    );
}

/// Prints the cost of a bare round trip (one getTime) and of an empty step; asserts only that they are sane.
#[test]
fn round_trip_timing() {
    let dir = Scratch::new("timing");
    let mut sumo = launch(&junction(&dir, ""));
    let n = 2000;
    let started = Instant::now();
    for _ in 0..n {
        sumo.time().unwrap();
    }
    let get = started.elapsed() / n;
    let started = Instant::now();
    for _ in 0..n {
        sumo.simulation_step().unwrap();
    }
    let step = started.elapsed() / n;
    eprintln!("round trip (getTime): {get:?}; empty simulation step: {step:?}");
    assert!(get < Duration::from_millis(20) && step < Duration::from_millis(20), "{get:?} {step:?}");
}

#[test]
fn crossing_collision_is_reported() {
    let dir = Scratch::new("collision");
    // The S→N and W→E straight movements cross inside the junction; both vehicles start 100 m out at the same
    // time and hold 13.89 m/s with every check off.
    let vehicles = r#"
        <vehicle id="s" type="car" depart="0" departSpeed="max"><route edges="S2C C2N"/></vehicle>
        <vehicle id="w" type="car" depart="0" departSpeed="max"><route edges="W2C C2E"/></vehicle>"#;
    let mut sumo = launch(&junction(&dir, vehicles));
    sumo.subscribe_junction_context("C", 1000.0, &[vehicle::SPEED, vehicle::LANE_ID]).unwrap();
    sumo.subscribe_simulation(&SIM_VARS).unwrap();
    let mut batch = StepBatch::new();
    let mut colliding = None;
    let mut records = Vec::new();
    for _ in 0..200 {
        let s = step(&mut sumo, &mut batch);
        for id in &s.departed {
            batch.set_speed_mode(id, SPEED_MODE_ALL_CHECKS_OFF).set_speed(id, 13.89);
        }
        records.extend(s.collisions.iter().cloned());
        if !s.colliding.is_empty() && colliding.is_none() {
            colliding = Some((s.time, s.colliding.clone(), s.collisions.clone()));
        }
        if s.vehicles.is_empty() && s.time > 1.0 {
            break;
        }
    }
    let (time, ids, details) = colliding.expect("no collision reported");
    let ids: BTreeSet<&str> = ids.iter().map(String::as_str).collect();
    assert_eq!(ids, BTreeSet::from(["s", "w"]));
    assert!((6.0..10.0).contains(&time), "collision at {time}");
    assert_eq!(details.len(), 1, "{details:?}");
    let c = &details[0];
    assert_eq!(c.kind, "junction");
    assert!(c.lane.starts_with(":C_"), "{}", c.lane);
    assert_eq!(BTreeSet::from([c.collider.as_str(), c.victim.as_str()]), BTreeSet::from(["s", "w"]));
    assert_eq!((c.collider_type.as_str(), c.victim_type.as_str()), ("car", "car"));
    assert!((c.collider_speed - 13.89).abs() < 1e-6 && (c.victim_speed - 13.89).abs() < 1e-6, "{c:?}");
    // Under `warn` the record repeats while the vehicles overlap.
    assert!(records.len() >= details.len());
    eprintln!("collision at t = {time}: {c:?}; {} records in all", records.len());
    // SUMO's warning reaches the client through a pipe read by another thread, possibly after the step's
    // answer: give it a moment on a busy machine.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while !sumo.output_tail(50).contains("junction collision") && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    assert!(sumo.output_tail(50).contains("junction collision"), "{}", sumo.output_tail(50));
}

#[test]
fn a_rejected_command_keeps_the_step() {
    let dir = Scratch::new("rejected");
    let mut sumo =
        launch(&junction(&dir, r#"<vehicle id="a" type="car" depart="0"><route edges="S2C C2N"/></vehicle>"#));
    sumo.subscribe_simulation(&SIM_VARS).unwrap();
    let mut batch = StepBatch::new();
    batch.set_speed("ghost", 3.0);
    match sumo.step(&mut batch) {
        Err(TraciError::Rejected { failures, step: Some(step) }) => {
            assert_eq!(failures.len(), 1);
            assert_eq!(failures[0].object.as_deref(), Some("ghost"));
            assert!(failures[0].description.contains("ghost"), "{}", failures[0].description);
            assert_eq!(step.departed, ["a"]);
            assert!((step.time - STEP).abs() < 1e-9);
        }
        other => panic!("{other:?}"),
    }
    assert!(batch.is_empty());
    let s = sumo.simulation_step().unwrap();
    assert!((s.time - 2.0 * STEP).abs() < 1e-9);
    // A single get on an unknown vehicle is a typed command error.
    match sumo.vehicle_route("ghost") {
        Err(TraciError::Command(f)) => assert!(f.description.contains("ghost"), "{f}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn killed_sumo_makes_the_next_step_fail_fast() {
    let dir = Scratch::new("killed");
    let mut sumo =
        launch(&junction(&dir, r#"<vehicle id="a" type="car" depart="0"><route edges="S2C C2N"/></vehicle>"#));
    sumo.set_io_timeout(Duration::from_secs(5)).unwrap();
    for _ in 0..5 {
        sumo.simulation_step().unwrap();
    }
    sumo.kill_process().unwrap();
    let started = Instant::now();
    let err = sumo.simulation_step().unwrap_err();
    assert!(started.elapsed() < Duration::from_secs(3), "took {:?}", started.elapsed());
    assert!(matches!(err, TraciError::Io { .. }), "{err}");
    assert!(err.to_string().contains("exited"), "{err}");
    assert!(matches!(sumo.simulation_step(), Err(TraciError::Broken(_))));
}

#[cfg(unix)]
#[test]
fn a_hung_sumo_times_out() {
    let dir = Scratch::new("hung");
    let mut sumo =
        launch(&junction(&dir, r#"<vehicle id="a" type="car" depart="0"><route edges="S2C C2N"/></vehicle>"#));
    sumo.simulation_step().unwrap();
    let pid = sumo.pid().unwrap().to_string();
    let stopped = std::process::Command::new("kill").args(["-STOP", &pid]).status().unwrap();
    assert!(stopped.success());
    sumo.set_io_timeout(Duration::from_millis(300)).unwrap();
    let started = Instant::now();
    let err = sumo.simulation_step().unwrap_err();
    let took = started.elapsed();
    let _ = std::process::Command::new("kill").args(["-CONT", &pid]).status();
    assert!(matches!(err, TraciError::Timeout { .. }), "{err}");
    assert!(took >= Duration::from_millis(250) && took < Duration::from_secs(3), "took {took:?}");
    assert!(matches!(sumo.simulation_step(), Err(TraciError::Broken(_))));
    // Dropping kills the process without waiting on it.
    let started = Instant::now();
    drop(sumo);
    assert!(started.elapsed() < Duration::from_secs(5));
}

#[test]
fn bogus_configurations_give_sumos_message() {
    let dir = Scratch::new("bogus");
    let missing = dir.0.join("missing.sumocfg");
    let err = Sumo::launch(&LaunchConfig::new().config_file(&missing)).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, TraciError::Launch(_)), "{text}");
    assert!(text.contains("Could not access configuration"), "{text}");

    let err = Sumo::launch(&LaunchConfig::new().net_file(fixture("junction.net.xml")).args(["--no-such-option", "1"]))
        .unwrap_err();
    assert!(err.to_string().contains("No option with the name 'no-such-option'"), "{err}");

    let broken =
        dir.write("broken.rou.xml", "<routes><vehicle id=\"x\" depart=\"0\"><route edges=\"NOPE\"/></vehicle>");
    let err = Sumo::launch(&config(&fixture("junction.net.xml"), &broken)).unwrap_err();
    assert!(err.to_string().contains("Error"), "{err}");

    let err = Sumo::launch(&LaunchConfig::new().net_file(fixture("junction.net.xml")).args(["--remote-port", "1"]))
        .unwrap_err();
    assert!(err.to_string().contains("--remote-port"), "{err}");

    let err = Sumo::launch(&LaunchConfig::new().binary(dir.0.join("no-sumo-here"))).unwrap_err();
    assert!(err.to_string().contains("no-sumo-here"), "{err}");
}

#[test]
fn log_file_and_output_tail() {
    let dir = Scratch::new("log");
    let log = dir.0.join("sumo.log");
    let mut sumo = launch(
        &junction(&dir, r#"<vehicle id="a" type="car" depart="0"><route edges="S2C C2N"/></vehicle>"#).log_file(&log),
    );
    let mut batch = StepBatch::new();
    batch.set_speed("ghost", 1.0);
    assert!(sumo.step(&mut batch).is_err());
    let status = sumo.close().unwrap().unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("Answered with error to command 0xc4"), "{text}");
}

/// A TraCI port someone else listens on: SUMO cannot bind it and quits, while the client's connection reaches
/// the other program, which never answers. The handshake watches the child, so the error comes at once (not
/// after the I/O timeout) and names the port; an unset port is picked free and works meanwhile.
#[test]
fn a_taken_port_is_named_not_waited_on() {
    let dir = Scratch::new("port");
    let taken = std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap();
    let port = taken.local_addr().unwrap().port();
    let vehicles = r#"<vehicle id="a" type="car" depart="0"><route edges="S2C C2N"/></vehicle>"#;
    let started = Instant::now();
    let err = Sumo::launch(&junction(&dir, vehicles).port(port).io_timeout(Duration::from_secs(30))).unwrap_err();
    let took = started.elapsed();
    let text = err.to_string();
    assert!(matches!(err, TraciError::Launch(_)), "{text}");
    assert!(took < Duration::from_secs(5), "took {took:?}: {text}");
    assert!(text.contains(&format!("TraCI port {port} is already in use")), "{text}");
    assert!(text.contains("Address already in use"), "{text}");

    let mut sumo = launch(&junction(&dir, vehicles));
    assert_ne!(sumo.port(), port);
    sumo.simulation_step().unwrap();
    drop(taken);
    // A free port given explicitly is used.
    let free = sumo_traci::free_port().unwrap();
    let mut fixed = launch(&junction(&dir, vehicles).port(free));
    assert_eq!(fixed.port(), free);
    fixed.simulation_step().unwrap();
}
