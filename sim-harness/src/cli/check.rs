//! `check`: an eval report against the paper's claims, the reference's numbers and `onnx/metrics.json`.

use std::path::PathBuf;

use super::Failure;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    /// `report.json` written by `eval`.
    #[arg(long)]
    report: PathBuf,
    /// Committed expectations (skipped when the file does not exist).
    #[arg(long, default_value = "onnx/metrics.json")]
    metrics: PathBuf,
    /// First set the report's scenario's expectations in this file from the report (margins in
    /// `sim_harness::check`), keeping the other scenario's, then check against it.
    #[arg(long, value_name = "METRICS")]
    write_metrics: Option<PathBuf>,
    /// Print the verdict as one JSON document on stdout (`sim_harness::check::Verdict`) instead of text;
    /// the exit status is the same.
    #[arg(long)]
    json: bool,
    /// Exit 3 when any claim fails (the paper's, the reference's numbers), not only a regression guard.
    #[arg(long)]
    require_claims: bool,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let Args { report, metrics, write_metrics, json, require_claims } = args;
    let metrics = match write_metrics {
        Some(path) => {
            let (report_value, _) = sim_harness::check::load(&report, &path)?;
            let written = sim_harness::check::write_metrics(&path, &report_value)?;
            let json = serde_json::to_string(&written).map_err(|e| e.to_string())?;
            eprintln!("wrote {}: {json}", path.display());
            path
        }
        None => metrics,
    };
    let (report_value, metrics_value) = sim_harness::check::load(&report, &metrics)?;
    let claims = sim_harness::check::check(&report_value, metrics_value.as_ref());
    let verdict = sim_harness::check::Verdict::new(&report, &metrics, metrics_value.is_some(), claims);
    if json {
        println!("{}", serde_json::to_string_pretty(&verdict).map_err(|e| e.to_string())?);
    } else {
        if !verdict.metrics_found {
            println!("(no {}: only claims and reference numbers are checked)", metrics.display());
        }
        for c in &verdict.claims {
            let guard = if c.regression_guard { " [regression guard]" } else { "" };
            println!("{:<6} {}: {}{guard}", if c.holds { "holds" } else { "FAILS" }, c.claim, c.figure);
        }
    }
    let regressions = verdict.regressions;
    if regressions > 0 {
        return Err(Failure::Regression(format!("{regressions} regression(s) against {}", metrics.display())));
    }
    let failing = verdict.claims.iter().filter(|c| !c.holds).count();
    if require_claims && failing > 0 {
        return Err(Failure::Regression(format!("{failing} claim(s) fail (--require-claims)")));
    }
    Ok(())
}
