//! `run`: one closed-loop run in real SUMO, every decision through the RSU runtime, and its output files.

use std::path::PathBuf;

use clap::ValueEnum;
use rsu_runtime::adversarial::{Adversary, OmegaFlip};
use sim_harness::closed_loop::{self, LoopConfig};
use sim_harness::metrics::TripMetrics;
use sim_harness::table::{csv, write_output};

use super::args::{OnOff, ScenarioName, SimArgs, fmt_opt};
use super::policy::{AnyPolicy, load_policy};

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    sim: SimArgs,
    /// Trade-off weight ω ∈ [0, 1].
    #[arg(long, default_value_t = 0.5)]
    omega: f32,
    /// Output folder.
    #[arg(long, default_value = "results/run")]
    out: PathBuf,
    /// The RSU's liveness watcher and fallback (`off`: what the policy does alone).
    #[arg(long, value_enum, default_value_t = OnOff::On)]
    liveness: OnOff,
    /// Run an adversarial policy instead of the model (`hold`, `brake`, `throttle`, `noise`: they ignore
    /// `--model`), or the model with its sign flipped from ω 0.5 on (`omega-flip`).
    #[arg(long, value_enum)]
    adversary: Option<AdversaryArg>,
}

/// `run --adversary` (`rsu_runtime::adversarial`).
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum AdversaryArg {
    /// Always 0 m/s².
    Hold,
    /// Always the lower bound (−5 m/s²).
    Brake,
    /// Always the upper bound (5 m/s²).
    Throttle,
    /// The lower or the upper bound at random per vehicle and step (seeded by `--seed`).
    Noise,
    /// The model's proposals, negated when ω ≥ 0.5.
    OmegaFlip,
}

impl AdversaryArg {
    fn name(self) -> &'static str {
        match self {
            AdversaryArg::Hold => "hold",
            AdversaryArg::Brake => "brake",
            AdversaryArg::Throttle => "throttle",
            AdversaryArg::Noise => "noise",
            AdversaryArg::OmegaFlip => "omega-flip",
        }
    }

    /// The policy `run` drives: an adversary, or `model` flipped.
    fn policy(self, model: AnyPolicy<'_>, seed: u64) -> AnyPolicy<'_> {
        let adversary = |a| AnyPolicy::Adversary(a);
        match self {
            AdversaryArg::Hold => adversary(Adversary::hold()),
            AdversaryArg::Brake => adversary(Adversary::brake()),
            AdversaryArg::Throttle => adversary(Adversary::throttle()),
            AdversaryArg::Noise => adversary(Adversary::noise(seed)),
            AdversaryArg::OmegaFlip => AnyPolicy::Flipped(Box::new(OmegaFlip::new(model))),
        }
    }
}

pub fn run(args: Args) -> Result<(), String> {
    let Args { sim, omega, out, liveness, adversary } = args;
    if !(0.0..=1.0).contains(&omega) {
        return Err(format!("--omega must lie in [0, 1], got {omega}"));
    }
    sim.validate()?;
    let spec = sim.spec();
    let config = LoopConfig {
        spec,
        seed: sim.seed.seed,
        omega,
        shield: sim.shield(),
        work_dir: out.join("sumo"),
        gui: sim.gui,
        coupling: sim.coupling(),
        liveness: liveness == OnOff::On,
    };
    let model = load_policy(&sim.model.model, sim.backend.backend, Some(sim.scenario))?;
    let instance = model.policy.instance()?;
    let instance = match adversary {
        Some(adversary) => adversary.policy(instance, sim.seed.seed),
        None => instance,
    };
    let result = closed_loop::run(&config, instance)
        .map_err(|e| format!("run at ω {omega} (seed {}, {} veh/h): {e}", sim.seed.seed, sim.demand))?;
    let demand = (sim.scenario == ScenarioName::Paper).then_some(sim.demand);
    // What the run was, so that its command can be rebuilt from run.json alone.
    let settings = serde_json::json!({
        "model": &model.label,
        "model_source": &model.source,
        "adversary": adversary.map(AdversaryArg::name),
        "scenario": sim.scenario.name(),
        "demand_veh_h": demand,
        "seed": sim.seed.seed,
        "duration_s": config.spec.duration_s(),
        "omega": omega,
        "shield": config.shield,
        "liveness": config.liveness,
        "backend": sim.backend.backend.label(),
        "coupling": config.coupling,
        "harness": sim_harness::harness_version(),
    });
    write_run(&out, &result, demand, adversary.map(AdversaryArg::name), settings)?;
    if let Some(t) = result.stalled_at_s {
        eprintln!(
            "sim-harness: warning: the run stalled at t = {t:.1} s: no trip finished for {} s with {} vehicles \
             in the network (their state and last advice: {})",
            closed_loop::STALL_AFTER_S,
            result.stall_forensics.len(),
            out.join("stall.csv").display()
        );
    }
    println!(
        "{} steps in {:.1} s ({:.0} steps/s); {} planned, {} departed, {} trips{}, mean travel time {}, CO2 per petrol trip {}, Δ_F {}, {} collisions, {} liveness fallbacks; wrote {}",
        result.steps,
        result.wall_s,
        result.steps as f64 / result.wall_s.max(1e-9),
        result.planned,
        result.departed,
        result.trips.len(),
        super::eval::queued_text(&result.served),
        fmt_opt(result.mean_travel_time_s(), "s"),
        fmt_opt(result.co2_per_petrol_trip_g(), "g"),
        fmt_opt(result.fairness_gap_s(), "s"),
        result.collisions,
        result.liveness_entries,
        out.display()
    );
    Ok(())
}

/// Writes run.json (summary and trips), trips.csv, steps.csv, collisions.csv (what the RSU told each
/// colliding vehicle over the 3 s before; only the header without a collision), stall.csv (every vehicle
/// in the network when the run stalled, if it did) and stall_history.csv (every decision from
/// [`closed_loop::STALL_LEAD_S`] before the last finished trip up to the stall), each atomically.
fn write_run(
    out: &std::path::Path,
    r: &closed_loop::RunResult,
    demand_veh_h: Option<f64>,
    adversary: Option<&str>,
    settings: serde_json::Value,
) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let summary = serde_json::json!({
        "config": settings,
        "omega": r.omega,
        "demand_veh_h": demand_veh_h,
        "shield": r.shield,
        "steps": r.steps,
        "wall_s": r.wall_s,
        "collisions": r.collisions,
        "stalled_at_s": r.stalled_at_s,
        "adversary": adversary,
        "planned": r.planned,
        "departed": r.departed,
        "trips": r.trips.len(),
        "served": r.served,
        "served_fraction": r.served.served_fraction(),
        "mean_waiting_delay_s": r.served.mean_waiting_delay_s(),
        "mean_travel_time_s": r.mean_travel_time_s(),
        "co2_per_petrol_trip_g": r.co2_per_petrol_trip_g(),
        "fairness_gap_s": r.fairness_gap_s(),
        "advisories": {
            "advised": r.advised,
            "substituted_by_the_shield": r.substituted,
            "deferred_by_the_shield": r.deferred,
            "held_in_junction_by_the_shield": r.held_in_junction,
            "local_planning": r.local_planning,
        },
        "liveness": {
            "enabled": r.liveness,
            "fallback_entries": r.liveness_entries,
            "junction_stalls": r.liveness_junction_stalls,
            "fallback_vehicle_steps": r.liveness_vehicle_steps,
            "concerned_vehicle_steps": r.liveness_concerned_steps,
        },
        "mean_reward": {
            "efficiency": mean(r.step_records.iter().map(|s| s.reward.efficiency)),
            "environment": mean(r.step_records.iter().map(|s| s.reward.environment)),
            "safety": mean(r.step_records.iter().map(|s| s.reward.safety)),
            "omega": mean(r.step_records.iter().map(|s| s.reward_omega)),
        },
    });
    let write = |name: &str, text: String| write_output(out, name, &text);
    write("run.json", serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?)?;
    let header = "vehicle,petrol,origin,destination,turn,planned_depart_s,arrival_s,travel_time_s,co2_mg";
    let trips = csv(header, &r.trips, |t| {
        let (origin, destination, turn) = sim_harness::scenario::movement(t.path);
        format!(
            "{},{},{origin},{destination},{turn},{:.1},{:.1},{:.2},{:.1}",
            t.vehicle,
            t.petrol,
            t.planned_depart_s,
            t.arrival_s,
            t.travel_time_s(),
            t.co2_mg
        )
    });
    write("trips.csv", trips)?;
    // Per movement, the figures every summary reports (metrics::TripMetrics), for the movements with trips.
    let opt = |v: Option<f64>| v.map_or_else(String::new, |v| format!("{v:.2}"));
    let movements = (0..sim_harness::scenario::MOVEMENTS).filter_map(|path| {
        let trips = r.trips.iter().filter(|t| t.path == path);
        let m = TripMetrics::of(trips.map(|t| (t.petrol, t.travel_time_s(), t.co2_mg / 1000.0)));
        (m.trips > 0).then_some((path, m))
    });
    let header = "origin,destination,turn,trips,petrol_trips,mean_travel_time_s,co2_per_petrol_trip_g,fairness_gap_s";
    let movements = csv(header, movements, |(path, m)| {
        let (origin, destination, turn) = sim_harness::scenario::movement(path);
        format!(
            "{origin},{destination},{turn},{},{},{},{},{}",
            m.trips,
            m.petrol_trips,
            opt(m.mean_travel_time_s),
            opt(m.co2_per_petrol_trip_g),
            opt(m.fairness_gap_s)
        )
    });
    write("movements.csv", movements)?;
    // decision_us last: it is this machine's timing, every other column is the simulation's.
    let steps_header =
        "time_s,vehicles,advised,mean_speed_mps,petrol_co2_mg,collisions,r_eff,r_env,r_saf,r_omega,decision_us";
    let steps = csv(steps_header, &r.step_records, |s| {
        format!(
            "{:.1},{},{},{:.4},{:.2},{},{:.6},{:.6},{},{:.6},{:.1}",
            s.time_s,
            s.vehicles,
            s.advised,
            s.mean_speed_mps,
            s.petrol_co2_mg,
            s.collisions,
            s.reward.efficiency,
            s.reward.environment,
            s.reward.safety,
            s.reward_omega,
            s.decision_us
        )
    });
    write("steps.csv", steps)?;
    let control_header = "time_s,vehicle,lane,lane_position_m,speed_mps,accel_mps2,local_planning";
    let control_line = |c: &closed_loop::ControlRecord| {
        let accel = c.accel_mps2.map_or_else(String::new, |a| format!("{a:.3}"));
        let reason = c.local_planning.as_deref().unwrap_or("");
        format!("{:.1},{},{},{:.2},{:.2},{accel},{reason}", c.time_s, c.vehicle, c.lane, c.lane_position_m, c.speed_mps)
    };
    write("collisions.csv", csv(control_header, &r.collision_forensics, control_line))?;
    write("stall.csv", csv(control_header, &r.stall_forensics, control_line))?;
    write("stall_history.csv", csv(control_header, &r.stall_history, control_line))
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}
