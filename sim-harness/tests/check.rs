//! `check` on the committed evaluation report (`sim-harness/figures/report.json`).

use std::path::Path;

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
        paper: Some(Expectations { min_hypervolume: Some(hv + 1.0), max_collisions: Some(0), min_front_size: Some(1) }),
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
