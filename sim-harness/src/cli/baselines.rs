//! `baselines`: SUMO's own junction controls and the RSU's FCFS and shield-only baselines, as a table and
//! `baselines.json`.

use std::path::PathBuf;

use rsu_runtime::onnx::write_atomically;
use sim_harness::baselines::{self, BaselineResult};
use sim_harness::scenario::{JunctionControl, PAPER_VEHICLES_PER_HOUR, ScenarioSpec};

use super::args::{ScenarioName, SeedArg, check_demand, check_duration};

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    /// `paper` only (continuous demand).
    #[arg(long, value_enum, default_value_t = ScenarioName::Paper)]
    scenario: ScenarioName,
    /// Simulated seconds.
    #[arg(long, default_value_t = 600.0, allow_negative_numbers = true)]
    duration: f64,
    /// Total demand of the paper scenario, veh/h (Poisson, split equally over the 12 movements), as for
    /// `run` and `eval`.
    #[arg(long, value_name = "VEH_PER_H", default_value_t = PAPER_VEHICLES_PER_HOUR, allow_negative_numbers = true)]
    demand: f64,
    #[command(flatten)]
    seed: SeedArg,
    /// Also run FCFS with the shield off.
    #[arg(long)]
    fcfs_no_shield: bool,
    /// Output folder.
    #[arg(long, default_value = "results/baselines")]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<(), String> {
    let Args { scenario, duration, demand, seed: SeedArg { seed }, fcfs_no_shield, out } = args;
    let out = out.as_path();
    if scenario != ScenarioName::Paper {
        return Err("baselines need the paper's continuous demand (--scenario paper)".into());
    }
    check_duration(duration)?;
    check_demand(demand)?;
    let spec = ScenarioSpec::paper_with(duration, demand);
    let mut rows: Vec<BaselineResult> = Vec::new();
    for control in [JunctionControl::Priority, JunctionControl::AllwayStop, JunctionControl::TrafficLightActuated] {
        rows.push(baselines::run_sumo_baseline(control, &spec, seed, &out.join(control.name()))?);
    }
    rows.push(baselines::run_fcfs_baseline(&spec, seed, true, &out.join("fcfs"))?);
    rows.push(baselines::run_shield_full_throttle_baseline(&spec, seed, &out.join("shield_full_throttle"))?);
    if fcfs_no_shield {
        rows.push(baselines::run_fcfs_baseline(&spec, seed, false, &out.join("fcfs_no_shield"))?);
    }
    let f = |v: Option<f64>| v.map_or_else(|| "n/a".to_string(), |v| format!("{v:.2}"));
    println!("paper scenario, {demand} veh/h, {duration} s, seed {seed}");
    println!(
        "{:<24} {:>7} {:>8} {:>6} {:>7} {:>14} {:>9} {:>9} {:>12} {:>11} {:>9} {:>8} {:>10}",
        "baseline",
        "planned",
        "departed",
        "trips",
        "served",
        "queued (wait)",
        "mean TT",
        "p95 TT",
        "CO2/petrol",
        "petrol g/s",
        "v m/s",
        "Δ_F s",
        "collisions"
    );
    for r in &rows {
        println!(
            "{:<24} {:>7} {:>8} {:>6} {:>7} {:>14} {:>9} {:>9} {:>12} {:>11} {:>9} {:>8} {:>10}",
            r.name,
            r.planned.map_or_else(|| "n/a".to_string(), |p| p.to_string()),
            r.served.map_or_else(|| "n/a".to_string(), |s| s.departed.to_string()),
            r.trips,
            r.served().map_or_else(|| "n/a".to_string(), |s| format!("{:.1}%", 100.0 * s)),
            r.served.map_or_else(
                || "n/a".to_string(),
                |s| match s.mean_waiting_delay_s() {
                    Some(wait) => format!("{} ({wait:.0} s)", s.waiting_to_enter),
                    None => "0".to_string(),
                }
            ),
            f(r.mean_travel_time_s),
            f(r.p95_travel_time_s),
            f(r.co2_per_petrol_trip_g),
            f(r.mean_petrol_co2_g_s),
            f(r.mean_speed_mps),
            f(r.fairness_gap_s),
            r.collisions
        );
    }
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let path = out.join("baselines.json");
    let json = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
    write_atomically(&path, json.as_bytes()).map_err(|e| format!("writing {}: {e}", path.display()))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}
