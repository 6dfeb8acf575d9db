//! The same junction as `examples/junction.rs`, with SUMO inside this process through libsumo (feature
//! `libsumo`): no socket, one simulation per process. Prints each vehicle's speed every second.
//!
//! ```sh
//! cargo run -p sumo-traci --features libsumo --example libsumo_step
//! ```

use std::path::Path;

use sumo_traci::TraciError;
use sumo_traci::libsumo::Libsumo;

fn main() -> Result<(), TraciError> {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let (net, routes) = (fixtures.join("junction.net.xml"), fixtures.join("junction.rou.xml"));
    let options =
        ["-n".as_ref(), net.as_os_str(), "-r".as_ref(), routes.as_os_str(), "--step-length".as_ref(), "0.1".as_ref()];
    let mut sumo = Libsumo::start::<&std::ffi::OsStr>(&options)?;
    let mut seen = 0;
    loop {
        let step = sumo.step()?;
        seen += step.departed.len();
        if (step.time * 10.0).round() as i64 % 10 == 0 {
            for (id, vars) in &step.vehicles {
                println!("t = {:5.1} s: {id} {:5.2} m/s", step.time, vars.speed.unwrap_or_default());
            }
        }
        if seen > 0 && step.vehicles.is_empty() {
            break;
        }
    }
    sumo.close()
}
