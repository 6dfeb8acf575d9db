//! Starts `sumo` on the junction shipped in `tests/fixtures/`, subscribes to every vehicle around junction `C`,
//! holds one car at 5 m/s, and prints each vehicle's speed and lane every second until the network is empty.
//!
//! ```sh
//! cargo run -p sumo-traci --example junction
//! ```
//!
//! SUMO 1.28 is found through `$SUMO_HOME`, a virtual environment (`pip install eclipse-sumo==1.28.0`) or `PATH`.

use std::path::Path;

use sumo_traci::ids::{simulation, vehicle};
use sumo_traci::{LaunchConfig, SPEED_MODE_ALL_CHECKS_OFF, StepBatch, Sumo, TraciError};

fn main() -> Result<(), TraciError> {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let config = LaunchConfig::new()
        .net_file(fixtures.join("junction.net.xml"))
        .route_files(fixtures.join("junction.rou.xml"))
        .step_length(0.1)
        .seed(1);
    let mut sumo = Sumo::launch(&config)?;
    let (api, software) = sumo.version();
    println!("connected to {software} (TraCI API {api}) on port {}", sumo.port());

    sumo.subscribe_junction_context("C", 200.0, &[vehicle::SPEED, vehicle::LANE_ID, vehicle::POSITION])?;
    sumo.subscribe_simulation(&[simulation::DEPARTED_IDS, simulation::ARRIVED_IDS])?;

    let mut batch = StepBatch::new();
    loop {
        let step = sumo.step(&mut batch)?;
        for id in &step.departed {
            println!("t = {:5.1} s: {id} departed", step.time);
            if id == "e" {
                // Every check off: SUMO drives this car at exactly 5 m/s, whatever is in front of it.
                batch.set_speed_mode(id, SPEED_MODE_ALL_CHECKS_OFF).set_speed(id, 5.0);
            }
        }
        if (step.time * 10.0).round() as i64 % 10 == 0 {
            for (id, vars) in &step.vehicles {
                let (x, y) = vars.position.unwrap_or_default();
                println!(
                    "t = {:5.1} s: {id} {:5.2} m/s on {} at ({x:.1}, {y:.1})",
                    step.time,
                    vars.speed.unwrap_or_default(),
                    vars.lane_id.as_deref().unwrap_or("?")
                );
            }
        }
        for id in &step.arrived {
            println!("t = {:5.1} s: {id} arrived", step.time);
        }
        if sumo.min_expected_number()? == 0 {
            break;
        }
    }
    let status = sumo.close()?;
    println!("SUMO exited: {status:?}");
    Ok(())
}
