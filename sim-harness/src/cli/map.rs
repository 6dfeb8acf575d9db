//! `map`: a scenario's SUMO network (netconvert) and the intersection map made from its lane shapes.

use std::path::PathBuf;

use rsu_runtime::map::ConflictKind;
use rsu_runtime::onnx::write_atomically;
use sim_harness::sumo_map::{self, Scenario};

use super::args::ScenarioArg;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    /// Scenario.
    #[arg(long, value_enum)]
    scenario: ScenarioArg,
    /// Postcard map to write [default: <scenarios>/<scenario>/map.postcard].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Network to write [default: <scenarios>/<scenario>/<scenario>.net.xml].
    #[arg(long)]
    net: Option<PathBuf>,
    /// Directory holding the scenarios' plain-XML sources.
    #[arg(long, default_value = "sim-harness/scenarios")]
    scenarios: PathBuf,
    /// netconvert to run [default: $SUMO_HOME/bin, then a virtual environment's bin, then PATH].
    #[arg(long)]
    netconvert: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<(), String> {
    let Args { scenario, out, net, scenarios, netconvert } = args;
    let scenario = Scenario::from(scenario);
    let netconvert = match netconvert {
        Some(path) => path,
        None => sumo_map::locate_netconvert().map_err(|e| e.to_string())?,
    };
    let out = out.unwrap_or_else(|| scenario.map(&scenarios));
    let net = net.unwrap_or_else(|| scenario.net(&scenarios));
    let built = sumo_map::build_scenario(&netconvert, &scenarios, scenario, &net).map_err(|e| e.to_string())?;
    let bytes = built.to_postcard().map_err(|e| e.to_string())?;
    write_atomically(&out, &bytes).map_err(|e| format!("writing {}: {e}", out.display()))?;
    print_map_summary(scenario, &built);
    eprintln!("wrote {} and {} ({} bytes) with {}", net.display(), out.display(), bytes.len(), netconvert.display());
    Ok(())
}

fn print_map_summary(scenario: Scenario, built: &sumo_map::SumoMap) {
    let map = &built.map;
    println!("scenario {}: {} paths, speed limit {} m/s", scenario.name(), map.path_count(), map.speed_limit_mps());
    println!("path  from exit turn      entry_m  exit_m  length_m  lanes");
    for id in 0..map.path_count() as u8 {
        let Some(p) = map.path(id) else { continue };
        let lanes = built.lanes.get(id as usize).map(|l| l.join(" ")).unwrap_or_default();
        println!(
            "{id:>4}  {:>4} {:>4} {:<8} {:>8.2} {:>7.2} {:>9.2}  {lanes}",
            sumo_map::ARMS[p.approach as usize % 4],
            sumo_map::ARMS[p.exit as usize % 4],
            format!("{:?}", p.turn),
            p.entry_m,
            p.exit_m,
            p.length_m
        );
    }
    let crossings = map.conflicts().iter().filter(|c| c.kind == ConflictKind::Crossing).count();
    println!(
        "{} conflicts ({crossings} crossings, {} merges)",
        map.conflicts().len(),
        map.conflicts().len() - crossings
    );
    for c in map.conflicts() {
        let kind = format!("{:?}", c.kind);
        let shape = match c.kind {
            ConflictKind::Crossing => format!("angle {:>5.1}°", c.angle_rad.to_degrees()),
            ConflictKind::Merge => format!("bodies touch {:.1} m before", c.overlap_m),
        };
        println!("  {:>2} x {:>2}  {kind:<8}  s_a {:>7.2}  s_b {:>7.2}  {shape}", c.path_a, c.path_b, c.s_a_m, c.s_b_m);
    }
}
