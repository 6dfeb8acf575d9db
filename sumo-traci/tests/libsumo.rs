//! The libsumo backend (feature `libsumo`) against a real SUMO 1.28: one simulation per process, SUMO's failures
//! as errors rather than panics, steps like TraCI's, and the stdout diversion for protocols spoken on stdout.
#![cfg(feature = "libsumo")]

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use sumo_traci::TraciError;
use sumo_traci::libsumo::{Libsumo, divert_stdout};

/// libsumo allows one simulation per process: the tests of this file take turns.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

#[test]
fn one_simulation_per_process_and_errors_not_panics() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // A configuration SUMO cannot load is an error naming the start.
    let missing = std::env::temp_dir().join("rsu-libsumo-no-such-config.sumocfg");
    let error = Libsumo::start(&["-c".as_ref(), missing.as_os_str()]).unwrap_err().to_string();
    assert!(error.contains("starting SUMO"), "{error}");

    // A second simulation while one is open is refused, and allowed again once it is closed.
    let (net, routes) = (fixture("junction.net.xml"), fixture("junction.rou.xml"));
    let options = [
        "-n".as_ref(),
        net.as_os_str(),
        "-r".as_ref(),
        routes.as_os_str(),
        "--step-length".as_ref(),
        "0.1".as_ref(),
        "--no-step-log".as_ref(),
        "true".as_ref(),
    ];
    let mut first = Libsumo::start::<&std::ffi::OsStr>(&options).expect("libsumo starts");
    let refused = Libsumo::start::<&std::ffi::OsStr>(&options).unwrap_err();
    assert!(matches!(refused, TraciError::LibsumoBusy), "{refused}");
    assert!(refused.to_string().contains("one simulation per process"), "{refused}");
    let step = first.step().expect("a step");
    assert!((step.time - 0.1).abs() < 1e-9, "time after one step {}", step.time);
    // An unknown vehicle is SUMO's error, returned.
    let unknown = first.set_speed("no-such-vehicle", 3.0).unwrap_err().to_string();
    assert!(unknown.contains("setSpeed") && unknown.contains("no-such-vehicle"), "{unknown}");
    first.close().expect("closes");
    let second = Libsumo::start::<&std::ffi::OsStr>(&options).expect("starts again after the close");
    second.close().expect("closes");
}

/// The child half of `libsumo_diverted_stdout_keeps_stray_output_out_of_the_protocol`, run by it in a process of
/// its own (diverting changes the whole process's descriptor 1); without its variable it returns at once.
#[test]
fn libsumo_stdout_diversion_child() {
    if std::env::var_os(DIVERSION_CHILD).is_none() {
        return;
    }
    let mut protocol = divert_stdout().expect("stdout diverted");
    // What SUMO could print in the serving process: through Rust's stdout and straight to descriptor 1.
    println!("stray text on stdout");
    std::io::Write::write_all(&mut std::fs::File::options().write(true).open("/dev/stdout").unwrap(), b"more stray")
        .unwrap();
    std::io::Write::write_all(&mut protocol, b"<frame>").unwrap();
}

const DIVERSION_CHILD: &str = "RSU_TEST_DIVERSION_CHILD";

/// `divert_stdout` (what `serve --sumo libsumo` calls before its first frame): afterwards the frames reach the
/// original stdout and nothing else does; what the process prints on stdout lands in stderr.
#[test]
fn libsumo_diverted_stdout_keeps_stray_output_out_of_the_protocol() {
    let output = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "libsumo_stdout_diversion_child", "--nocapture", "--test-threads=1"])
        .env(DIVERSION_CHILD, "1")
        .output()
        .expect("the test binary runs");
    let (stdout, stderr) = (String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "child failed: {stdout}\n{stderr}");
    // The test runner's own lines before the test ran are on stdout too; the stray text must not be.
    assert!(stdout.contains("<frame>"), "stdout: {stdout}");
    assert!(!stdout.contains("stray"), "stdout: {stdout}");
    assert!(stderr.contains("stray text on stdout") && stderr.contains("more stray"), "stderr: {stderr}");
}

/// A libsumo step reports what a TraCI junction context subscription covering the whole network reports: the
/// same time, vehicles (their seven variables), departures and arrivals, step for step.
#[test]
fn a_libsumo_step_is_the_traci_step() {
    use sumo_traci::ids::{simulation, vehicle};
    use sumo_traci::{LaunchConfig, StepBatch, Sumo};

    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (net, routes) = (fixture("junction.net.xml"), fixture("junction.rou.xml"));
    let vars = [
        vehicle::SPEED,
        vehicle::ACCELERATION,
        vehicle::POSITION,
        vehicle::ANGLE,
        vehicle::LANE_POSITION,
        vehicle::CO2_EMISSION,
        vehicle::LANE_ID,
    ];
    let mut traci = Sumo::launch(&LaunchConfig::new().net_file(&net).route_files(&routes).step_length(0.1))
        .unwrap_or_else(|e| panic!("{e}"));
    traci.subscribe_junction_context("C", 1000.0, &vars).unwrap();
    traci.subscribe_simulation(&[simulation::DEPARTED_IDS, simulation::ARRIVED_IDS]).unwrap();
    let options =
        ["-n".as_ref(), net.as_os_str(), "-r".as_ref(), routes.as_os_str(), "--step-length".as_ref(), "0.1".as_ref()];
    let mut libsumo = Libsumo::start::<&std::ffi::OsStr>(&options).expect("libsumo starts");
    let mut batch = StepBatch::new();
    let mut arrived = 0;
    for _ in 0..600 {
        let a = traci.step(&mut batch).unwrap();
        let b = libsumo.step().unwrap();
        assert_eq!(a.time, b.time);
        assert_eq!(a.vehicles, b.vehicles, "t = {}", a.time);
        assert_eq!((&a.departed, &a.arrived), (&b.departed, &b.arrived), "t = {}", a.time);
        arrived += a.arrived.len();
        if arrived == 4 {
            break;
        }
    }
    assert_eq!(arrived, 4, "every car of junction.rou.xml arrives within 60 s");
    libsumo.close().unwrap();
    traci.close().unwrap();
}
