//! Scenario generation against real SUMO (1.28.0 in `.venv`, as for the map tests): reproducibility, the
//! paper's Poisson demand, the reference episode, and the baseline junction controls.
//!
//! Every check runs on fixed seeds, so the statistical bounds (3σ of the Poisson or binomial count) are met or
//! missed deterministically, not by chance on a given run.
//!
//! `cargo test -p sim-harness --test scenario -- --ignored --nocapture baseline_table` prints the SUMO-driver
//! baselines (1800 s of the paper demand per junction control).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU32, Ordering};

use sim_harness::scenario::{
    self, Demand, JunctionControl, PlannedVehicle, PoissonForm, Powertrain, ScenarioFiles, ScenarioSpec, TripInfo,
};

/// A fresh temporary directory, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("sim-harness-scenario-test-{}-{n}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn sumo() -> Command {
    scenario::sumo_command().unwrap_or_else(|e| panic!("these tests need SUMO: {e}"))
}

/// Runs `sumo -c` on the generated configuration (plus `extra` options) and reads its tripinfo output.
fn run(files: &ScenarioFiles, extra: &[&str]) -> Vec<TripInfo> {
    run_with_log(files, extra).0
}

/// [`run`], also returning what SUMO wrote to stderr (its warnings).
fn run_with_log(files: &ScenarioFiles, extra: &[&str]) -> (Vec<TripInfo>, String) {
    let output =
        sumo().arg("-c").arg(&files.config).args(extra).output().unwrap_or_else(|e| panic!("cannot run sumo: {e}"));
    assert!(
        output.status.success(),
        "sumo -c {} failed ({}):\n{}",
        files.config.display(),
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    (scenario::read_tripinfos(&files.tripinfo).unwrap(), String::from_utf8_lossy(&output.stderr).into_owned())
}

/// |count − mean| within 3σ of a Poisson (σ² = mean) or binomial count.
fn within_3_sigma(count: usize, mean: f64, variance: f64) -> bool {
    (count as f64 - mean).abs() <= 3.0 * variance.sqrt()
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn electric_count(vehicles: &[PlannedVehicle]) -> usize {
    vehicles.iter().filter(|v| v.powertrain == Powertrain::Electric).count()
}

#[test]
fn same_seed_gives_the_same_bytes_and_another_seed_other_bytes() {
    let (a, b, c) = (Scratch::new("a"), Scratch::new("b"), Scratch::new("c"));
    for spec in [ScenarioSpec::paper(), ScenarioSpec::reference()] {
        let fa = scenario::write(&spec, 7, a.path()).unwrap();
        let fb = scenario::write(&spec, 7, b.path()).unwrap();
        let fc = scenario::write(&spec, 8, c.path()).unwrap();
        assert_eq!(read(&fa.routes), read(&fb.routes), "{:?}: routes differ for the same seed", spec.scenario);
        assert_eq!(read(&fa.config), read(&fb.config), "{:?}: configs differ for the same seed", spec.scenario);
        assert_eq!(fa.vehicles, fb.vehicles);
        assert_ne!(read(&fa.routes), read(&fc.routes), "{:?}: routes equal for seeds 7 and 8", spec.scenario);
        assert_ne!(read(&fa.config), read(&fc.config), "{:?}: configs equal for seeds 7 and 8", spec.scenario);
        assert_ne!(fa.sumo_seed, fc.sumo_seed);
        assert_ne!(fa.vehicles, fc.vehicles);
        let config = String::from_utf8(read(&fa.config)).unwrap();
        assert!(config.contains(&format!("<seed value=\"{}\"/>", fa.sumo_seed)), "{config}");
        assert!(config.contains(&format!("<net-file value=\"{}\"/>", fa.net.display())), "{config}");
        assert_eq!(fa.net, std::fs::canonicalize(spec.scenario.net(&spec.scenarios_dir)).unwrap());
    }
    // Episode seeds: distinct per episode, a function of the experiment seed.
    let seeds: Vec<u64> = (0..1000).map(|e| scenario::episode_seed(3, e)).collect();
    let mut unique = seeds.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), seeds.len());
    assert_eq!(scenario::episode_seed(3, 17), seeds[17]);
    assert_ne!(scenario::episode_seed(4, 17), seeds[17]);
}

#[test]
fn paper_demand_is_poisson_1200_per_hour_over_12_movements() {
    let spec = ScenarioSpec::paper();
    let hour = scenario::plan(&spec, 42).unwrap();
    assert!(within_3_sigma(hour.len(), 1200.0, 1200.0), "{} vehicles in 3600 s", hour.len());
    let n = hour.len() as f64;
    assert!(within_3_sigma(electric_count(&hour), n * 0.5, n * 0.25), "{} of {n} electric", electric_count(&hour));
    let mut per_path = [0usize; 12];
    for v in &hour {
        per_path[usize::from(v.path)] += 1;
    }
    assert!(per_path.iter().all(|&k| within_3_sigma(k, 100.0, 100.0)), "per movement: {per_path:?}");
    assert!(hour.windows(2).all(|w| w[0].depart_step <= w[1].depart_step), "not in departure order");
    assert!(hour.iter().all(|v| v.depart_step < 36_000));
    assert!(hour.iter().enumerate().all(|(i, v)| v.id == format!("v{i}")));
    // Inter-arrival times of one movement: exponential with mean 36 s (3σ of the mean of ~100 samples).
    let starts: Vec<f64> = hour.iter().filter(|v| v.path == 4).map(PlannedVehicle::depart_s).collect();
    let gaps: Vec<f64> = starts.windows(2).map(|w| w[1] - w[0]).collect();
    let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
    assert!((mean - 36.0).abs() < 3.0 * 36.0 / (gaps.len() as f64).sqrt(), "mean gap {mean} s");

    // A shorter run is a prefix of a longer one with the same seed.
    let ten_minutes = scenario::plan(&spec.clone().with_duration_s(600.0), 42).unwrap();
    let prefix: Vec<_> = hour.iter().filter(|v| v.depart_step < 6000).cloned().collect();
    assert_eq!(ten_minutes, prefix);
    // The electric share does not move the arrivals; the scale multiplies the demand.
    let all_petrol = scenario::plan(&spec.clone().with_poisson(|p| p.electric_share = 0.0), 42).unwrap();
    assert_eq!(electric_count(&all_petrol), 0);
    let steps = |v: &[PlannedVehicle]| v.iter().map(|v| (v.depart_step, v.path)).collect::<Vec<_>>();
    assert_eq!(steps(&all_petrol), steps(&hour));
    let all_electric = scenario::plan(&spec.clone().with_poisson(|p| p.electric_share = 1.0), 42).unwrap();
    assert_eq!(electric_count(&all_electric), all_electric.len());
    let double = scenario::plan(&spec.clone().with_poisson(|p| p.scale = 2.0), 42).unwrap();
    assert!(within_3_sigma(double.len(), 2400.0, 2400.0), "{} vehicles at 2x", double.len());
    assert!(scenario::plan(&spec.clone().with_poisson(|p| p.electric_share = 1.5), 42).is_err());
    assert!(scenario::plan(&spec.with_poisson(|p| p.scale = 0.0), 42).is_err());
}

#[test]
fn paper_demand_runs_in_sumo_with_both_powertrains() {
    let dir = Scratch::new("paper-600");
    let spec = ScenarioSpec::paper().with_duration_s(600.0);
    let files = scenario::write(&spec, 42, dir.path()).unwrap();
    assert_eq!(files.end_s, 600.0);
    let planned = &files.vehicles;
    assert!(within_3_sigma(planned.len(), 200.0, 200.0), "{} planned in 600 s", planned.len());
    let (trips, log) = run_with_log(&files, &["--tripinfo-output.write-unfinished", "true"]);
    assert!(!log.contains("Warning"), "SUMO warned:\n{log}");
    // Every planned vehicle was inserted (unfinished ones are written too).
    assert_eq!(trips.len(), planned.len(), "tripinfo records vs planned vehicles");
    let by_id: BTreeMap<&str, &PlannedVehicle> = planned.iter().map(|v| (v.id.as_str(), v)).collect();
    let mut counts: BTreeMap<Powertrain, usize> = BTreeMap::new();
    for trip in &trips {
        let plan = by_id[trip.id.as_str()];
        let powertrain = trip.powertrain().unwrap_or_else(|| panic!("{}: type {}", trip.id, trip.vtype));
        assert_eq!(powertrain, plan.powertrain, "{}", trip.id);
        *counts.entry(powertrain).or_default() += 1;
        assert!((trip.planned_depart_s() - plan.depart_s()).abs() < 1e-6, "{}: planned departure", trip.id);
        assert!(trip.depart_delay_s >= 0.0);
        if !trip.arrived() {
            continue;
        }
        let co2 = trip.co2_mg.expect("emissions device");
        let electricity = trip.electricity_wh.expect("emissions device");
        match powertrain {
            Powertrain::Electric => assert!(co2 == 0.0 && electricity != 0.0, "{}: EV CO2 {co2} mg", trip.id),
            Powertrain::Petrol => assert!(co2 > 0.0 && electricity == 0.0, "{}: petrol CO2 {co2} mg", trip.id),
        }
        assert!(trip.travel_time_s() >= trip.duration_s - 1e-6);
    }
    let n = trips.len() as f64;
    let electric = counts.get(&Powertrain::Electric).copied().unwrap_or(0);
    assert!(within_3_sigma(electric, n * 0.5, n * 0.25), "{electric} of {n} electric");
    assert!(trips.iter().filter(|t| t.arrived()).count() as f64 > 0.9 * n);
    assert!(scenario::read_collisions(&files.collisions).unwrap().is_empty(), "SUMO's drivers collided");
}

#[test]
fn paper_demand_as_sumo_flows() {
    let dir = Scratch::new("paper-flows");
    let spec = ScenarioSpec::paper().with_duration_s(600.0).with_poisson(|p| p.form = PoissonForm::SumoFlows);
    let files = scenario::write(&spec, 42, dir.path()).unwrap();
    assert!(files.vehicles.is_empty());
    let routes = String::from_utf8(read(&files.routes)).unwrap();
    assert_eq!(routes.matches("period=\"exp(0.027777777777777776)\"").count(), 12, "{routes}");
    let trips = run(&files, &["--tripinfo-output.write-unfinished", "true"]);
    assert!(within_3_sigma(trips.len(), 200.0, 200.0), "{} inserted in 600 s", trips.len());
    let n = trips.len() as f64;
    let electric = trips.iter().filter(|t| t.powertrain() == Some(Powertrain::Electric)).count();
    assert!(trips.iter().all(|t| t.powertrain().is_some()));
    assert!(within_3_sigma(electric, n * 0.5, n * 0.25), "{electric} of {n} electric");
}

#[test]
fn reference_episode_has_four_vehicles_at_rest() {
    let spec = ScenarioSpec::reference();
    assert_eq!(spec.horizon_steps, 1000);
    // Over many episodes: one vehicle per approach, exactly 2 electric, every turn and every pair of EVs drawn.
    let mut turns = [[0usize; 3]; 4];
    let mut pairs: BTreeMap<Vec<u8>, usize> = BTreeMap::new();
    for episode in 0..600 {
        let vehicles = scenario::plan(&spec, scenario::episode_seed(1, episode)).unwrap();
        assert_eq!(vehicles.len(), 4);
        let approaches: Vec<u8> = vehicles.iter().map(PlannedVehicle::approach).collect();
        assert_eq!(approaches, [0, 1, 2, 3]);
        assert!(vehicles.iter().all(|v| v.depart_step == 0));
        assert_eq!(electric_count(&vehicles), 2);
        for v in &vehicles {
            turns[usize::from(v.approach())][usize::from(v.turn())] += 1;
        }
        let ev: Vec<u8> =
            vehicles.iter().filter(|v| v.powertrain == Powertrain::Electric).map(|v| v.approach()).collect();
        *pairs.entry(ev).or_default() += 1;
    }
    // 200 expected per cell (binomial 600, 1/3) and 100 per pair (600, 1/6).
    assert!(turns.iter().flatten().all(|&k| within_3_sigma(k, 200.0, 600.0 / 3.0 * 2.0 / 3.0)), "{turns:?}");
    assert_eq!(pairs.len(), 6, "{pairs:?}");
    assert!(pairs.values().all(|&k| within_3_sigma(k, 100.0, 600.0 / 6.0 * 5.0 / 6.0)), "{pairs:?}");

    let dir = Scratch::new("reference");
    let files = scenario::write(&spec, 5, dir.path()).unwrap();
    assert_eq!(files.end_s, 100.0);
    let (trips, log) = run_with_log(&files, &[]);
    assert!(!log.contains("Warning"), "SUMO warned:\n{log}");
    assert_eq!(trips.len(), 4, "all four finish within 1000 steps with SUMO's drivers");
    let mut lanes: Vec<&str> = trips.iter().map(|t| t.depart_lane.as_str()).collect();
    lanes.sort_unstable();
    assert_eq!(lanes, ["E2C_0", "N2C_0", "S2C_0", "W2C_0"]);
    for trip in &trips {
        let plan = files.vehicles.iter().find(|v| v.id == trip.id).unwrap();
        assert_eq!(trip.powertrain(), Some(plan.powertrain));
        assert_eq!((trip.depart_s, trip.depart_delay_s, trip.depart_speed, trip.depart_pos_m), (0.0, 0.0, 0.0, 0.0));
        let [from, _] = scenario::path_edges(plan.path);
        assert_eq!(trip.depart_lane, format!("{from}_0"));
        let co2 = trip.co2_mg.unwrap();
        assert_eq!(co2 > 0.0, plan.powertrain == Powertrain::Petrol, "{}: CO2 {co2} mg", trip.id);
    }
    assert_eq!(trips.iter().filter(|t| t.powertrain() == Some(Powertrain::Electric)).count(), 2);
    let routes = String::from_utf8(read(&files.routes)).unwrap();
    assert!(routes.contains("emissionClass=\"HBEFA3/PC_G_EU4\""));
    assert!(matches!(spec.demand, Demand::Episode(_)));
}

#[test]
fn baseline_controls_build_and_run_collision_free() {
    let priority = scenario::plan(&ScenarioSpec::paper().with_duration_s(300.0), 11).unwrap();
    for control in [JunctionControl::AllwayStop, JunctionControl::TrafficLightActuated] {
        let (a, b) = (Scratch::new(control.name()), Scratch::new(control.name()));
        let spec = ScenarioSpec::paper().with_duration_s(300.0).with_junction(control);
        let files = scenario::write(&spec, 11, a.path()).unwrap();
        // The same demand as on the committed network, and the same bytes from a second build.
        assert_eq!(files.vehicles, priority);
        let again = scenario::write(&spec, 11, b.path()).unwrap();
        assert_eq!(read(&files.net), read(&again.net), "{}: network not reproducible", control.name());
        assert_eq!(files.net, a.path().join(format!("paper.{}.net.xml", control.name())));

        let net = String::from_utf8(read(&files.net)).unwrap();
        let doc = roxmltree::Document::parse(&net).unwrap();
        let centre = doc.descendants().find(|n| n.has_tag_name("junction") && n.attribute("id") == Some("C")).unwrap();
        let tl = doc.descendants().find(|n| n.has_tag_name("tlLogic"));
        match control {
            JunctionControl::AllwayStop => {
                assert_eq!(centre.attribute("type"), Some("allway_stop"));
                assert!(tl.is_none());
            }
            _ => {
                assert_eq!(centre.attribute("type"), Some("traffic_light"));
                assert_eq!(tl.and_then(|t| t.attribute("type")), Some("actuated"));
            }
        }

        let (trips, log) = run_with_log(&files, &["--tripinfo-output.write-unfinished", "true"]);
        assert!(!log.contains("Warning"), "{}: SUMO warned:\n{log}", control.name());
        assert_eq!(trips.len(), priority.len(), "{}: every planned vehicle inserted", control.name());
        let arrived = trips.iter().filter(|t| t.arrived()).count();
        assert!(arrived as f64 > 0.8 * trips.len() as f64, "{}: only {arrived} arrived", control.name());
        let collisions = scenario::read_collisions(&files.collisions).unwrap();
        assert!(collisions.is_empty(), "{}: {collisions:?}", control.name());

        // The reference network (centre radius 7.44 m kept) builds and runs an episode with the same control.
        let c = Scratch::new(control.name());
        let files = scenario::write(&ScenarioSpec::reference().with_junction(control), 11, c.path()).unwrap();
        let nodes = String::from_utf8(read(&c.path().join(format!("reference.{}.nod.xml", control.name())))).unwrap();
        assert!(nodes.contains("radius=\"7.44\""), "{nodes}");
        let trips = run(&files, &[]);
        assert_eq!(trips.iter().filter(|t| t.arrived()).count(), 4, "{}: reference episode", control.name());
        assert!(scenario::read_collisions(&files.collisions).unwrap().is_empty());
    }
}

/// Mean of an iterator, NaN when empty.
fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// An environment variable parsed, or the default.
fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// The SUMO-driver baselines of the paper demand for every junction control. `BASELINE_SECONDS` (1800),
/// `BASELINE_SEED` (42), `BASELINE_SCALE` (1) and `BASELINE_SIGMA` (0) change the run; with `BASELINE_OUT` set
/// the files are kept in `$BASELINE_OUT/<control>/`.
#[test]
#[ignore = "prints the SUMO-driver baselines; about 5 s"]
fn baseline_table() {
    let seconds: f64 = env_or("BASELINE_SECONDS", 1800.0);
    let seed: u64 = env_or("BASELINE_SEED", 42);
    let scale: f64 = env_or("BASELINE_SCALE", 1.0);
    let sigma: f64 = env_or("BASELINE_SIGMA", 0.0);
    let keep = std::env::var_os("BASELINE_OUT").map(PathBuf::from);
    println!(
        "paper demand (1200 veh/h x {scale}, 50 % EV), {seconds} s, seed {seed}, SUMO drivers (sigma {sigma}), \
         collision.action remove"
    );
    println!(
        "| junction control | planned | arrived | mean travel from planned departure (s) | p95 (s) | mean depart \
         delay (s) | mean waiting (s) | mean time loss (s) | CO2 per petrol trip (g) | EV Wh per trip | collisions |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for control in JunctionControl::ALL {
        let scratch = Scratch::new(control.name());
        let dir = keep.as_ref().map_or_else(|| scratch.path().to_path_buf(), |k| k.join(control.name()));
        let mut spec =
            ScenarioSpec::paper().with_duration_s(seconds).with_junction(control).with_poisson(|p| p.scale = scale);
        spec.vehicle.sigma = sigma;
        let files = scenario::write(&spec, seed, &dir).unwrap();
        let trips = run(&files, &[]);
        let arrived: Vec<&TripInfo> = trips.iter().filter(|t| t.arrived()).collect();
        let mut travel: Vec<f64> = arrived.iter().map(|t| t.travel_time_s()).collect();
        travel.sort_by(f64::total_cmp);
        let p95 = travel.get(((travel.len() as f64 * 0.95) as usize).min(travel.len().saturating_sub(1)));
        let of = |p: Powertrain| arrived.iter().filter(move |t| t.powertrain() == Some(p));
        println!(
            "| {} | {} | {} | {:.2} | {:.1} | {:.2} | {:.2} | {:.2} | {:.1} | {:.1} | {} |",
            control.name(),
            files.vehicles.len(),
            arrived.len(),
            mean(travel.iter().copied()),
            p95.copied().unwrap_or(f64::NAN),
            mean(arrived.iter().map(|t| t.depart_delay_s)),
            mean(arrived.iter().map(|t| t.waiting_time_s)),
            mean(arrived.iter().map(|t| t.time_loss_s)),
            mean(of(Powertrain::Petrol).map(|t| t.co2_mg.unwrap_or(f64::NAN) / 1000.0)),
            mean(of(Powertrain::Electric).map(|t| t.electricity_wh.unwrap_or(f64::NAN))),
            scenario::read_collisions(&files.collisions).unwrap().len(),
        );
    }
}
