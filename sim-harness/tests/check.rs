//! `check` on the committed evaluation report (`sim-harness/figures/report.json`).

mod common;

use std::path::Path;

use common::harness;

use sim_harness::check::{Expectations, MetricsFile, check, load};

fn committed() -> (sim_harness::eval::Report, Option<MetricsFile>) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    load(&dir.join("figures/report.json"), &dir.join("figures/no-metrics-here.json")).expect("committed report loads")
}

#[test]
fn claims_are_reported_with_their_figures() {
    let (report, metrics) = committed();
    assert!(metrics.is_none());
    let claims = check(&report, None);
    assert!(claims.iter().any(|c| c.claim.starts_with("speed rises with ω")));
    assert!(claims.iter().any(|c| c.claim.starts_with("Δ_F falls with ω")));
    assert!(claims.iter().all(|c| !c.regression_guard), "no metrics.json, no regression guard");
    assert!(claims.iter().all(|c| !c.figure.is_empty()));
}

#[test]
fn regressions_against_metrics_json_fail() {
    let (report, _) = committed();
    let hv = report.fronts.paper.hypervolume;
    let strict = MetricsFile {
        paper: Some(Expectations {
            min_hypervolume: Some(hv + 1.0),
            max_collisions: Some(0),
            min_front_size: Some(1),
            measured_on: None,
        }),
        reference: None,
    };
    let claims = check(&report, Some(&strict));
    let failed: Vec<&str> =
        claims.iter().filter(|c| c.regression_guard && !c.holds).map(|c| c.claim.as_str()).collect();
    assert!(failed.contains(&"hypervolume ≥ metrics.json"), "{failed:?}");
    let lenient = MetricsFile {
        paper: Some(Expectations {
            min_hypervolume: Some(hv - 1.0),
            max_collisions: Some(1000),
            min_front_size: Some(1),
            measured_on: None,
        }),
        reference: None,
    };
    assert!(check(&report, Some(&lenient)).iter().filter(|c| c.regression_guard).all(|c| c.holds));
}

#[test]
fn bad_files_give_clear_errors() {
    let dir = std::env::temp_dir().join(format!("rsu-check-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let garbage = dir.join("report.json");
    std::fs::write(&garbage, "{not json").unwrap();
    let e = load(&garbage, &dir.join("none.json")).err().unwrap();
    assert!(e.contains("not an eval report"), "{e}");
    let e = load(&dir.join("missing.json"), &dir.join("none.json")).err().unwrap();
    assert!(e.contains("missing.json"), "{e}");
    let _ = std::fs::remove_dir_all(dir);
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("rsu-check-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn expectations_from_a_report_keep_their_margins() {
    let (report, _) = committed();
    let e = Expectations::from_report(&report);
    let hv = report.fronts.paper.hypervolume;
    let min = e.min_hypervolume.unwrap();
    assert!(min <= 0.95 * hv && min > 0.95 * hv - 1e-3, "{min} vs {hv}");
    let collisions: usize = report.records.iter().map(|r| r.collisions).sum();
    assert_eq!(e.max_collisions, Some(collisions + 2));
    // One point fewer, but never below one point while the report has any.
    let size = report.fronts.paper.indices.len();
    assert_eq!(e.min_front_size, Some((size - 1).max(size.min(1))));
    assert!(
        check(&report, Some(&MetricsFile { paper: Some(e), reference: None }))
            .iter()
            .all(|c| c.holds || !c.regression_guard)
    );
}

#[test]
fn write_metrics_merges_with_the_other_scenario_and_refuses_garbage() {
    let (report, _) = committed();
    let d = temp_dir("merge");
    let path = d.join("metrics.json");
    let reference = Expectations { min_hypervolume: Some(13.0), max_collisions: Some(5), ..Default::default() };
    let before = MetricsFile { paper: None, reference: Some(reference.clone()) };
    std::fs::write(&path, serde_json::to_string(&before).unwrap()).unwrap();
    let written = sim_harness::check::write_metrics(&path, &report).unwrap();
    assert_eq!(written.reference, Some(reference));
    assert_eq!(written.paper, Some(Expectations::from_report(&report)));
    let (_, read_back) = load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("figures/report.json"), &path).unwrap();
    assert_eq!(read_back, Some(written));
    assert!(!d.read_dir().unwrap().any(|e| e.unwrap().file_name().to_string_lossy().contains(".tmp")));

    std::fs::write(&path, "{\"paper\": 3}").unwrap();
    let e = sim_harness::check::write_metrics(&path, &report).unwrap_err();
    assert!(e.contains("not a metrics file") && e.contains("metrics.json"), "{e}");
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\"paper\": 3}", "a bad file is left as it was");
    let _ = std::fs::remove_dir_all(d);
}

/// The committed `onnx/metrics.json` holds for the committed report: exit 0, with every guard named.
#[test]
fn committed_report_passes_the_committed_metrics() {
    let (code, text) = harness(&["check", "--report", "sim-harness/figures/report.json"]);
    assert_eq!(code, 0, "{text}");
    assert_eq!(text.matches("[regression guard]").count(), 3, "{text}");
    assert!(text.lines().filter(|l| l.contains("[regression guard]")).all(|l| l.starts_with("holds")), "{text}");
    assert!(!text.contains("no onnx/metrics.json"), "{text}");
}

/// A report worse than the expectations written from the committed one exits non-zero and names the guards.
#[test]
fn worse_report_than_expectations_fails() {
    let d = temp_dir("worse");
    let metrics = d.join("metrics.json");
    let committed = concat!(env!("CARGO_MANIFEST_DIR"), "/figures/report.json");
    let (code, text) = harness(&["check", "--report", committed, "--write-metrics", metrics.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("wrote") && metrics.exists(), "{text}");

    let mut report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(committed).unwrap()).unwrap();
    let hv = report["fronts"]["paper"]["hypervolume"].as_f64().unwrap();
    report["fronts"]["paper"]["hypervolume"] = serde_json::json!(hv * 0.9);
    let collisions = report["records"][0]["collisions"].as_u64().unwrap();
    report["records"][0]["collisions"] = serde_json::json!(collisions + 3);
    let worse = d.join("worse.json");
    std::fs::write(&worse, serde_json::to_string(&report).unwrap()).unwrap();
    let (code, text) = harness(&["check", "--report", worse.to_str().unwrap(), "--metrics", metrics.to_str().unwrap()]);
    assert_eq!(code, 3, "{text}");
    assert!(text.contains("FAILS  hypervolume ≥ metrics.json"), "{text}");
    assert!(text.contains("FAILS  collisions ≤ metrics.json"), "{text}");
    assert!(text.contains("2 regression(s)"), "{text}");
    let _ = std::fs::remove_dir_all(d);
}

/// `sim-harness ARGS` from the repository root: exit code, stdout alone (what `--json` writes), stderr.
fn harness_stdout(args: &[&str]) -> (i32, String, String) {
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_sim-harness"))
        .args(args)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .output()
        .expect("binary runs");
    let text = |bytes: &[u8]| String::from_utf8_lossy(bytes).into_owned();
    (output.status.code().unwrap_or(-1), text(&output.stdout), text(&output.stderr))
}

/// `check --json` prints the text output's verdict as one JSON document, with the same exit status.
#[test]
fn check_json_is_the_verdict_as_one_document() {
    let (code, text) = harness(&["check", "--report", "sim-harness/figures/report.json"]);
    assert_eq!(code, 0, "{text}");
    let (code, stdout, stderr) = harness_stdout(&["check", "--report", "sim-harness/figures/report.json", "--json"]);
    assert_eq!(code, 0, "{stderr}");
    let verdict: serde_json::Value = serde_json::from_str(&stdout).expect("stdout is one JSON document");
    assert_eq!(verdict["report"], "sim-harness/figures/report.json");
    assert_eq!(verdict["metrics"], "onnx/metrics.json");
    assert_eq!(verdict["metrics_found"], true);
    assert_eq!(verdict["regressions"], 0);
    let claims = verdict["claims"].as_array().unwrap();
    // One claim per line of the text verdict, in its order, with the same words.
    let lines: Vec<&str> = text.lines().filter(|l| l.starts_with("holds") || l.starts_with("FAILS")).collect();
    assert_eq!(claims.len(), lines.len(), "{stdout}");
    for (claim, line) in claims.iter().zip(&lines) {
        assert_eq!(line.starts_with("holds"), claim["holds"].as_bool().unwrap(), "{line}");
        assert!(line.contains(claim["claim"].as_str().unwrap()) && line.contains(claim["figure"].as_str().unwrap()));
        assert_eq!(line.ends_with("[regression guard]"), claim["regression_guard"].as_bool().unwrap(), "{line}");
    }
    assert_eq!(claims.iter().filter(|c| c["regression_guard"] == true).count(), 3);

    // A worse report: exit 1, and the document still comes, counting the regressions.
    let d = temp_dir("json");
    let committed = concat!(env!("CARGO_MANIFEST_DIR"), "/figures/report.json");
    let mut report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(committed).unwrap()).unwrap();
    let hv = report["fronts"]["paper"]["hypervolume"].as_f64().unwrap();
    report["fronts"]["paper"]["hypervolume"] = serde_json::json!(hv * 0.5);
    let worse = d.join("worse.json");
    std::fs::write(&worse, serde_json::to_string(&report).unwrap()).unwrap();
    let (code, stdout, stderr) = harness_stdout(&["check", "--report", worse.to_str().unwrap(), "--json"]);
    assert_eq!(code, 3, "{stderr}");
    let verdict: serde_json::Value = serde_json::from_str(&stdout).expect("stdout is one JSON document");
    assert_eq!(verdict["regressions"], 1, "{stdout}");
    assert!(stderr.contains("1 regression(s)"), "{stderr}");
    let failing: Vec<&serde_json::Value> = verdict["claims"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["regression_guard"] == true && c["holds"] == false)
        .collect();
    assert_eq!(failing.len(), 1);
    assert!(failing[0]["claim"].as_str().unwrap().contains("hypervolume"), "{stdout}");

    // Without a metrics file the document says so (the text output's note is not printed).
    let absent = d.join("absent.json");
    let (code, stdout, _) =
        harness_stdout(&["check", "--report", committed, "--metrics", absent.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0);
    let verdict: serde_json::Value = serde_json::from_str(&stdout).expect("stdout is one JSON document");
    assert_eq!(verdict["metrics_found"], false);
    assert!(verdict["claims"].as_array().unwrap().iter().all(|c| c["regression_guard"] == false));
    let _ = std::fs::remove_dir_all(d);
}
