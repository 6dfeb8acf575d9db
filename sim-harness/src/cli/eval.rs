//! `eval`: a policy over an ω sweep in real SUMO (Pareto fronts, hypervolumes, clusters, Δ_F trend).

use std::path::PathBuf;

use sim_harness::closed_loop;
use sim_harness::eval::{self, EvalConfig};
use sim_harness::metrics::ServedDemand;

use super::args::{ScenarioName, SimArgs, fmt_opt};
use super::policy::load_policy;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    sim: SimArgs,
    /// Number of ω values, linspace(0, 1, N).
    #[arg(long, default_value_t = 11)]
    omegas: usize,
    /// Episodes per ω (reference scenario).
    #[arg(long, default_value_t = 10, conflicts_with = "duration")]
    episodes: usize,
    /// Parallel SUMO runs [default: 2; with --gui, 1].
    #[arg(long)]
    jobs: Option<usize>,
    /// Output folder.
    #[arg(long, default_value = "results/eval")]
    out: PathBuf,
    /// Keep each job's SUMO files (DIR/sumo/<job>).
    #[arg(long)]
    keep: bool,
    /// Baselines to draw on the Pareto plot: a `baselines.json` written by `sim-harness baselines`.
    #[arg(long)]
    baselines: Option<PathBuf>,
    /// Print the summary as one JSON document on stdout (`sim_harness::eval::EvalSummary`) instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> Result<(), String> {
    let Args { sim, omegas, episodes, jobs, out, keep, baselines, json } = args;
    if sim.gui {
        let ignored = jobs.filter(|&j| j > 1).map(|j| format!(" (--jobs {j} ignored)")).unwrap_or_default();
        eprintln!("[eval] --gui: the jobs run one at a time in sumo-gui, finished ones are rerun{ignored}");
    }
    sim.validate()?;
    let jobs = if sim.gui { 1 } else { jobs.unwrap_or(2) };
    let baselines = read_baselines(baselines.as_deref())?;
    // Rows without a recorded demand ran the paper's.
    let paper = sim_harness::scenario::PAPER_VEHICLES_PER_HOUR;
    let elsewhere: Vec<String> = baselines
        .iter()
        .filter(|b| b.demand_veh_h.unwrap_or(paper) != sim.demand)
        .map(|b| format!("{} at {} veh/h", b.name, b.demand_veh_h.unwrap_or(paper)))
        .collect();
    if sim.scenario == ScenarioName::Paper && !elsewhere.is_empty() {
        eprintln!(
            "[eval] warning: the plotted baselines ran at another demand than this evaluation's {} veh/h: {}",
            sim.demand,
            elsewhere.join(", ")
        );
    }
    let model = load_policy(&sim.model.model, sim.backend.backend, Some(sim.scenario))?;
    let config = EvalConfig {
        scenario: sim.eval_scenario(),
        omegas,
        episodes,
        duration_s: sim.duration,
        demand_veh_h: sim.demand,
        seed: sim.seed.seed,
        backend: sim.backend.backend.label().to_string(),
        model: model.label.clone(),
        model_source: model.source.clone(),
        harness: Some(sim_harness::harness_version()),
        shield: sim.shield(),
        jobs,
        out_dir: out.clone(),
        keep,
        gui: sim.gui,
        coupling: sim.coupling(),
    };
    let report = eval::run_eval(&config, || model.policy.instance())?;
    for plot in eval::write_plots(&out, &report, &baselines)? {
        eprintln!("wrote {}", plot.display());
    }
    if json {
        let summary = eval::EvalSummary::new(&report, &out.join("report.json"));
        println!("{}", serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?);
        warn_stalled(&report);
        warn_unserved(&report);
    } else {
        print_eval_summary(&report, &out);
    }
    Ok(())
}

fn print_eval_summary(report: &eval::Report, out: &std::path::Path) {
    let front = &report.fronts.paper;
    println!(
        "{} ω, {} jobs run, {} reused, {:.1} s; paper front: {} policies, HV {:.4} (ref {:?}); reference front: {} policies, HV {:.4}",
        report.records.len(),
        report.jobs_run,
        report.jobs_reused,
        report.wall_s,
        front.indices.len(),
        front.hypervolume,
        front.hv_reference,
        report.fronts.reference.indices.len(),
        report.fronts.reference.hypervolume
    );
    for (rank, &i) in front.indices.iter().enumerate() {
        let r = &report.records[i];
        let cluster = report.clusters.labels.get(rank).and_then(|&l| report.clusters.names.get(l));
        println!(
            "  ω {:.3}: speed {}, petrol CO2 {}, Δ_F {}, {} collisions, {} [{}]",
            r.omega,
            fmt_opt(r.mean_speed_mps, "m/s"),
            fmt_opt(r.mean_petrol_co2_g_s, "g/s"),
            fmt_opt(r.fairness_gap_s, "s"),
            r.collisions,
            served_text(&r.served),
            cluster.map_or("", String::as_str)
        );
    }
    warn_stalled(report);
    warn_unserved(report);
    println!("wrote {}", out.join("report.json").display());
}

/// "207/212 served" and, where vehicles are still queued to enter, how many and how long they have waited.
fn served_text(served: &ServedDemand) -> String {
    format!("{}/{} served{}", served.arrived, served.offered, queued_text(served))
}

/// ", N queued to enter (mean wait W s)" where vehicles are still queued to enter, else empty.
pub(crate) fn queued_text(served: &ServedDemand) -> String {
    served.mean_waiting_delay_s().map_or_else(String::new, |wait| {
        format!(", {} queued to enter (mean wait {wait:.0} s)", served.waiting_to_enter)
    })
}

/// Warns on stderr of every ω that left vehicles queued to enter for longer than [`QUEUED_WARNING_S`] on
/// average: their trips are missing from the travel times, which then flatter the policy.
fn warn_unserved(report: &eval::Report) {
    for r in report.records.iter() {
        if let Some(wait) = r.served.mean_waiting_delay_s().filter(|&w| w >= QUEUED_WARNING_S) {
            eprintln!(
                "sim-harness: warning: ω {:.3}: {} of {} offered vehicles never entered (mean wait {wait:.0} s at the \
                 end); the travel times count only the {} finished trips",
                r.omega, r.served.waiting_to_enter, r.served.offered, r.served.arrived
            );
        }
    }
}

/// A mean wait to enter at the end of a run above which `eval` warns, s: a vehicle planned in the last step or
/// two is queued for an instant in any run; one waiting this long is held back by the traffic.
const QUEUED_WARNING_S: f64 = 5.0;

/// Warns on stderr of every ω with stalled episodes.
fn warn_stalled(report: &eval::Report) {
    for r in report.records.iter().filter(|r| r.stalled_episodes > 0) {
        eprintln!(
            "sim-harness: warning: ω {:.3}: {} of {} episodes stalled (no trip finished for {} s with vehicles in the \
             network; `run` at that ω writes their state to stall.csv)",
            r.omega,
            r.stalled_episodes,
            r.episodes,
            closed_loop::STALL_AFTER_S
        );
    }
}

/// Reads a `baselines.json` (from `sim-harness baselines`), if one is given.
fn read_baselines(path: Option<&std::path::Path>) -> Result<Vec<sim_harness::baselines::BaselineResult>, String> {
    let Some(path) = path else { return Ok(Vec::new()) };
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: not a baselines.json: {e}", path.display()))
}
