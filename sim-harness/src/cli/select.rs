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
    /// Largest mean petrol CO₂ rate, g/s.
    #[arg(long)]
    max_co2: f64,
    /// Smallest mean speed, m/s.
    #[arg(long)]
    min_speed: f64,
    /// Print the outcome as one JSON document on stdout (`sim_harness::eval::SelectSummary`; `selected` is
    /// null when none qualifies) instead of text; the exit status is the same (4 when none qualifies).
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let Args { report, max_co2, min_speed, json } = args;
    let pareto = eval::read_pareto_records(&report)?;
    let outcome = eval::select(&pareto, max_co2, min_speed);
    if json {
        let summary = eval::SelectSummary::new(&pareto, max_co2, min_speed, &outcome);
        println!("{}", serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?);
        return outcome.map(|_| ()).map_err(|_| Failure::NothingQualifies);
    }
    match outcome {
        Ok(selection) => {
            let r = &selection.record;
            println!(
                "selected ω = {:.4}: mean speed {}, mean petrol CO2 {}, Δ_F {}, mean travel time {}, {} collisions",
                r.omega,
                fmt_opt(r.mean_speed_mps, "m/s"),
                fmt_opt(r.mean_petrol_co2_g_s, "g/s"),
                fmt_opt(r.fairness_gap_s, "s"),
                fmt_opt(r.mean_travel_time_s, "s"),
                r.collisions
            );
            println!(
                "why: of {} Pareto policies, {} have mean petrol CO2 <= {max_co2} g/s and mean speed >= {min_speed} m/s; \
                 this one has the smallest |Δ_F| among them",
                selection.considered, selection.qualified
            );
        }
        Err(none) => {
            eprintln!(
                "no Pareto policy of {} has mean petrol CO2 <= {max_co2} g/s and mean speed >= {min_speed} m/s",
                report.display()
            );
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
