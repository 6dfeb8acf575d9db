//! `select`: the fairest Pareto policy of an evaluation report within CO₂ and speed limits.

use std::path::PathBuf;

use sim_harness::eval;

use super::Failure;
use super::args::fmt_opt;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    /// `report.json` written by `eval`.
    #[arg(long)]
    report: PathBuf,
    /// Largest mean petrol CO₂ rate, g/s (the paper's emission axis).
    #[arg(long, required_unless_present = "max_co2_per_trip")]
    max_co2: Option<f64>,
    /// Largest mean CO₂ per petrol trip, g (a slow policy lowers the rate and emits more per trip).
    #[arg(long, value_name = "G")]
    max_co2_per_trip: Option<f64>,
    /// Smallest mean speed, m/s (the paper's efficiency axis).
    #[arg(long, required_unless_present = "max_travel_time")]
    min_speed: Option<f64>,
    /// Largest mean travel time, s.
    #[arg(long, value_name = "S")]
    max_travel_time: Option<f64>,
    /// Print the outcome as one JSON document on stdout (`sim_harness::eval::SelectSummary`; `selected` is
    /// null when none qualifies) instead of text; the exit status is the same (4 when none qualifies).
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let Args { report, max_co2, max_co2_per_trip, min_speed, max_travel_time, json } = args;
    let limits = eval::Limits {
        max_co2_g_s: max_co2,
        max_co2_per_trip_g: max_co2_per_trip,
        min_speed_mps: min_speed,
        max_travel_time_s: max_travel_time,
    };
    for (flag, value) in [
        ("--max-co2", max_co2),
        ("--max-co2-per-trip", max_co2_per_trip),
        ("--min-speed", min_speed),
        ("--max-travel-time", max_travel_time),
    ] {
        if let Some(v) = value.filter(|v| !v.is_finite()) {
            return Err(Failure::Error(format!("{flag} must be a finite number, got {v}")));
        }
    }
    let pareto = eval::read_pareto_records(&report)?;
    let outcome = eval::select(&pareto, &limits);
    if json {
        let summary = eval::SelectSummary::new(&pareto, &limits, &outcome);
        println!("{}", serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?);
        return outcome.map(|_| ()).map_err(|_| Failure::NothingQualifies);
    }
    match outcome {
        Ok(selection) => {
            let r = &selection.record;
            let per_trip =
                r.co2_per_petrol_trip_g.map_or_else(String::new, |g| format!(", {g:.2} g CO2 per petrol trip"));
            println!(
                "selected ω = {:.4}: mean speed {}, mean petrol CO2 {}, Δ_F {}, mean travel time {}{per_trip}, {} collisions",
                r.omega,
                fmt_opt(r.mean_speed_mps, "m/s"),
                fmt_opt(r.mean_petrol_co2_g_s, "g/s"),
                fmt_opt(r.fairness_gap_s, "s"),
                fmt_opt(r.mean_travel_time_s, "s"),
                r.collisions
            );
            println!(
                "why: of {} Pareto policies, {} have {}; this one has the smallest |Δ_F| among them",
                selection.considered,
                selection.qualified,
                limits.describe()
            );
        }
        Err(none) => {
            eprintln!("no Pareto policy of {} has {}", report.display(), limits.describe());
            if none.closest.is_empty() {
                eprintln!("(the report's Pareto front is empty)");
            } else {
                eprintln!("closest misses:");
            }
            for (r, why) in &none.closest {
                eprintln!("  ω = {:.4}: {why}", r.omega);
            }
            return Err(Failure::NothingQualifies);
        }
    }
    Ok(())
}
