//! The ω-sweep evaluation against real SUMO (tiny), its resume from job files, and `select`'s rule.

use std::path::{Path, PathBuf};
use std::process::Command;

use rsu_runtime::graph::N_MAX;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use sim_harness::closed_loop::Coupling;
use sim_harness::eval::{self, EvalConfig, EvalScenario, Report};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rsu-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn tiny_config(out_dir: &Path) -> EvalConfig {
    EvalConfig {
        scenario: EvalScenario::Paper,
        omegas: 3,
        episodes: 1,
        duration_s: 30.0,
        demand_veh_h: 1200.0,
        seed: 3,
        backend: "native".into(),
        model: "embedded".into(),
        model_source: None,
        harness: None,
        shield: true,
        jobs: 2,
        out_dir: out_dir.to_path_buf(),
        keep: false,
        gui: false,
        coupling: Coupling::Traci,
    }
}

fn job_mtimes(dir: &Path) -> Vec<(PathBuf, std::time::SystemTime)> {
    let mut files: Vec<_> = std::fs::read_dir(dir.join("jobs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .map(|p| {
            let t = std::fs::metadata(&p).unwrap().modified().unwrap();
            (p, t)
        })
        .collect();
    files.sort();
    files
}

#[test]
fn tiny_paper_sweep_writes_a_report_and_resumes() {
    let dir = temp_dir("sweep");
    let config = tiny_config(&dir);
    let policy = || Ok(NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view()));
    let report = eval::run_eval(&config, policy).expect("evaluation runs");
    assert_eq!(report.jobs_run, 3);

    let text = std::fs::read_to_string(dir.join("report.json")).expect("report.json written");
    let parsed: serde_json::Value = serde_json::from_str(&text).expect("report.json parses");
    assert_eq!(parsed["report_version"], 1);
    let records = parsed["records"].as_array().unwrap();
    assert_eq!(records.len(), 3);
    assert_eq!(records[1]["omega"], 0.5);
    for r in records {
        assert!(r["mean_speed_mps"].as_f64().unwrap() > 0.0);
        assert!(r["mean_petrol_co2_g_s"].as_f64().unwrap() > 0.0);
        // Served demand beside the trips: every finished trip was offered and entered. (In 30 s the emission
        // end, which drives slowly, may not finish a trip yet.)
        let served = &r["served"];
        assert_eq!(served["arrived"], r["trips"]);
        assert!(served["departed"].as_u64().unwrap() > 0, "{r}");
        assert!(served["departed"].as_u64().unwrap() >= served["arrived"].as_u64().unwrap());
        assert!(served["offered"].as_u64().unwrap() >= served["departed"].as_u64().unwrap());
        assert!(r["served_fraction"].as_f64().is_some_and(|f| (0.0..=1.0).contains(&f)), "{r}");
    }
    assert!(records.iter().all(|r| r["omega"].as_f64().unwrap() < 0.5 || r["trips"].as_u64().unwrap() > 0));
    let _: Report = serde_json::from_str(&text).expect("report.json reads back as a Report");
    assert!(!report.fronts.paper.indices.is_empty(), "empty paper front");
    assert!(!report.fronts.reference.indices.is_empty(), "empty reference front");
    assert!(report.fronts.paper.hypervolume >= 0.0 && report.fronts.reference.hypervolume >= 0.0);
    assert_eq!(report.clusters.labels.len(), report.fronts.paper.indices.len());
    let per_omega = std::fs::read_to_string(dir.join("per_omega.csv")).unwrap();
    assert_eq!(per_omega.lines().count(), 4);
    let front = std::fs::read_to_string(dir.join("front.csv")).unwrap();
    assert!(front.lines().any(|l| l.starts_with("paper,0,")));
    assert!(!dir.join("sumo").exists(), "SUMO files are deleted without --keep");

    // Rerun: every job comes from its file, none is rewritten, the report is the same.
    let before = job_mtimes(&dir);
    assert_eq!(before.len(), 3);
    let again = eval::run_eval(&config, || -> Result<NativeActor<'static, N_MAX>, String> {
        Err("no job should need a policy on rerun".into())
    })
    .expect("rerun reuses the job files");
    assert_eq!((again.jobs_run, again.jobs_reused), (0, 3));
    assert_eq!(job_mtimes(&dir), before);
    assert_eq!(again.records, report.records);

    // A job file that other code ran (another shield, say: the build's fingerprint differs) is rerun.
    let job = dir.join("jobs").join("w001_e0000.json");
    let mut stale: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&job).unwrap()).unwrap();
    assert_eq!(stale["key"]["code"], eval::CODE_FINGERPRINT);
    stale["key"]["code"] = "an older build".into();
    std::fs::write(&job, serde_json::to_string(&stale).unwrap()).unwrap();
    let rerun = eval::run_eval(&config, policy).expect("evaluation reruns the stale job");
    assert_eq!((rerun.jobs_run, rerun.jobs_reused), (1, 2), "the stale job is rerun, the others reused");
    assert_eq!(rerun.records, report.records, "the same code gives the same records");

    // A job file of another configuration (here: more ω, so ω index 1 is 1/3, not 1/2) is not reused.
    let more = EvalConfig { omegas: 4, ..config };
    let partial = eval::run_eval(&more, policy).expect("evaluation with 4 ω runs");
    assert_eq!((partial.jobs_run, partial.jobs_reused), (3, 1), "only ω = 0 matches its old job file");
    let _ = std::fs::remove_dir_all(&dir);
}

fn write_report(dir: &Path) -> PathBuf {
    // Four ω; the paper front holds records 3, 2, 1 (record 0 is dominated).
    // Per trip, the faster ω are also the cleaner here: 50, 40, 30, 20 g and 35, 30, 25, 20 s.
    let record = |index: usize, omega: f64, speed: f64, co2: f64, gap: Option<f64>| {
        serde_json::json!({
            "index": index, "omega": omega, "mean_speed_mps": speed, "mean_petrol_co2_g_s": co2,
            "fairness_gap_s": gap, "mean_travel_time_s": 35.0 - 5.0 * index as f64,
            "co2_per_petrol_trip_g": 50.0 - 10.0 * index as f64, "collisions": 0
        })
    };
    let report = serde_json::json!({
        "report_version": 1,
        "records": [
            record(0, 0.0, 8.0, 3.0, Some(0.1)),
            record(1, 1.0 / 3.0, 9.0, 2.0, Some(-3.0)),
            record(2, 2.0 / 3.0, 11.0, 2.5, Some(1.5)),
            record(3, 1.0, 12.0, 3.5, Some(0.5)),
        ],
        "fronts": { "paper": { "indices": [3, 2, 1] } }
    });
    let path = dir.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report).unwrap()).unwrap();
    path
}

fn select(report: &Path, max_co2: &str, min_speed: &str) -> std::process::Output {
    select_args(report, &["--max-co2", max_co2, "--min-speed", min_speed])
}

fn select_args(report: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_sim-harness"))
        .args(["select", "--report"])
        .arg(report)
        .args(args)
        .output()
        .expect("sim-harness runs")
}

#[test]
fn select_picks_the_fairest_qualifying_pareto_policy() {
    let dir = temp_dir("select");
    let report = write_report(&dir);

    // CO₂ ≤ 3.6, speed ≥ 8.5: records 1, 2, 3 qualify; |Δ_F| 3.0, 1.5, 0.5 → ω = 1 (record 0's 0.1 is off-front).
    let out = select(&report, "3.6", "8.5");
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("selected ω = 1.0000"), "{stdout}");
    assert!(stdout.contains("3 Pareto policies, 3 have"), "{stdout}");

    // CO₂ ≤ 3.0: record 3 drops out; |Δ_F| 1.5 < 3.0 → ω = 2/3.
    let out = select(&report, "3.0", "8.5");
    assert_eq!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stdout).contains("selected ω = 0.6667"));

    // The library agrees.
    let pareto = eval::read_pareto_records(&report).unwrap();
    assert_eq!(eval::select(&pareto, &eval::Limits::rates(3.0, 8.5)).unwrap().record.index, 2);

    // Nothing qualifies: exit 4, closest misses named.
    let out = select(&report, "1.0", "13.0");
    assert_eq!(out.status.code(), Some(4));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("no Pareto policy"), "{stderr}");
    assert!(stderr.contains("closest misses") && stderr.contains("CO2") && stderr.contains("speed"), "{stderr}");
    let none = eval::select(&pareto, &eval::Limits::rates(1.0, 13.0)).unwrap_err();
    assert_eq!(none.closest.len(), 3);

    // Caps per trip instead of rates: records 1-3 emit 40, 30 and 20 g per petrol trip and take 30, 25 and 20 s.
    let out = Command::new(env!("CARGO_BIN_EXE_sim-harness"))
        .args(["select", "--report"])
        .arg(&report)
        .args(["--max-co2-per-trip", "35", "--max-travel-time", "26"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("selected ω = 1.0000") && stdout.contains("20.00 g CO2 per petrol trip"), "{stdout}");
    assert!(stdout.contains("CO2 per petrol trip <= 35 g and mean travel time <= 26 s"), "{stdout}");
    let limits = eval::Limits { max_co2_per_trip_g: Some(25.0), max_travel_time_s: Some(26.0), ..Default::default() };
    assert_eq!(eval::select(&pareto, &limits).unwrap().record.index, 3);
    let tight = eval::Limits { max_co2_per_trip_g: Some(10.0), min_speed_mps: Some(8.5), ..Default::default() };
    let none = eval::select(&pareto, &tight).unwrap_err();
    assert!(none.closest.iter().all(|(_, why)| why.contains("CO2 per petrol trip")), "{:?}", none.closest);
    // A limit of each kind is needed.
    let out = select_args(&report, &["--max-co2", "3"]);
    assert_eq!(out.status.code(), Some(2), "no speed or travel-time limit");

    // Missing or bad report: exit 1 with a clear message.
    let out = select(&dir.join("missing.json"), "3", "8");
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.json"));
    let bad = dir.join("bad.json");
    std::fs::write(&bad, "{\"hello\": 1}").unwrap();
    let out = select(&bad, "3", "8");
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not an evaluation report"));
    let _ = std::fs::remove_dir_all(&dir);
}

fn select_json(report: &Path, max_co2: &str, min_speed: &str) -> (Option<i32>, serde_json::Value) {
    let mut args = vec!["--json"];
    args.extend(["--max-co2", max_co2, "--min-speed", min_speed]);
    let out = Command::new(env!("CARGO_BIN_EXE_sim-harness"))
        .args(["select", "--report"])
        .arg(report)
        .args(&args)
        .output()
        .expect("sim-harness runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let value =
        serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("stdout is not one JSON document ({e}): {stdout}"));
    (out.status.code(), value)
}

/// `select --json`: the same choice as the text output, and on no choice `selected: null`, the closest misses
/// and the same exit status 4.
#[test]
fn select_json_gives_the_choice_or_the_closest_misses() {
    let dir = temp_dir("select-json");
    let report = write_report(&dir);
    let (code, chosen) = select_json(&report, "3.0", "8.5");
    assert_eq!(code, Some(0), "{chosen}");
    assert_eq!(chosen["selected"]["index"], 2, "{chosen}");
    assert!((chosen["selected"]["omega"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-6);
    assert_eq!(chosen["selected"]["fairness_gap_s"], 1.5);
    assert_eq!((chosen["considered"].as_u64(), chosen["qualified"].as_u64()), (Some(3), Some(2)));
    assert_eq!((chosen["max_co2_g_s"].as_f64(), chosen["min_speed_mps"].as_f64()), (Some(3.0), Some(8.5)));
    assert_eq!(chosen["closest"], serde_json::json!([]));

    let (code, none) = select_json(&report, "1.0", "13.0");
    assert_eq!(code, Some(4), "{none}");
    assert!(none["selected"].is_null() && none["qualified"] == 0, "{none}");
    let closest = none["closest"].as_array().unwrap();
    assert_eq!(closest.len(), 3);
    assert!(closest.iter().all(|m| m["why"].as_str().unwrap().contains("CO2") && m["record"]["omega"].is_number()));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `eval --json`: one JSON document on stdout that agrees with `report.json` (a tiny sweep, then its rerun from
/// the job files).
#[test]
fn eval_json_summarises_the_report() {
    let dir = temp_dir("eval-json");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../onnx/pareto.onnx");
    let run = || {
        let out = Command::new(env!("CARGO_BIN_EXE_sim-harness"))
            .args(["eval", "--json", "--model", model, "--omegas", "2", "--duration", "30", "--seed", "5"])
            .args(["--jobs", "2", "--out"])
            .arg(&dir)
            .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
            .output()
            .expect("sim-harness runs");
        assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        let value: serde_json::Value =
            serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("stdout is not one JSON document ({e}): {stdout}"));
        value
    };
    let summary = run();
    let report: Report = serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(summary["report"], dir.join("report.json").display().to_string());
    assert_eq!((summary["omegas"].as_u64(), summary["jobs_run"].as_u64()), (Some(2), Some(2)));
    assert_eq!(summary["jobs_reused"], 0);
    assert_eq!(summary["paper"]["hypervolume"].as_f64(), Some(report.fronts.paper.hypervolume));
    assert_eq!(summary["reference"]["hypervolume"].as_f64(), Some(report.fronts.reference.hypervolume));
    let omegas: Vec<f64> =
        summary["paper"]["policies"].as_array().unwrap().iter().map(|p| p["omega"].as_f64().unwrap()).collect();
    assert_eq!(omegas, report.fronts.paper.omegas.iter().map(|&w| f64::from(w)).collect::<Vec<_>>());
    let collisions: usize = report.records.iter().map(|r| r.collisions).sum();
    assert_eq!(summary["collisions"].as_u64(), Some(collisions as u64));
    let again = run();
    assert_eq!((again["jobs_run"].as_u64(), again["jobs_reused"].as_u64()), (Some(0), Some(2)));
    assert_eq!(again["paper"], summary["paper"]);
    let _ = std::fs::remove_dir_all(&dir);
}
