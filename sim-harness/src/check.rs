//! `sim-harness check`: a report against the paper's claims, the reference code's numbers, and the
//! committed `onnx/metrics.json`.
//!
//! Claims (the paper, Sec. 4.3): speed and CO₂ rise with ω, `Δ_F` falls with ω. Reference numbers
//! (`shared/reference-implementation.md` §14, `reference` scenario only): hypervolume 13.67 ± 0.56 under the
//! reference's objective definition, 8 crashes per 1000 evaluation episodes. Claims and reference numbers
//! are reported as holds / fails; only a **regression** against `metrics.json` (a committed expectation of
//! this project's own model) makes the command fail.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::eval::{EvalScenario, Report};

/// The reference's final mean hypervolume over 10 seeds.
pub const REFERENCE_HYPERVOLUME: f64 = 13.67;
/// Its standard deviation.
pub const REFERENCE_HYPERVOLUME_STD: f64 = 0.56;
/// The reference's final mean crashes per 1000 evaluation episodes.
pub const REFERENCE_CRASHES_PER_1000: f64 = 8.0;

/// Committed expectations of a model, per scenario (`onnx/metrics.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Expectations {
    /// Lowest acceptable hypervolume (paper definition, paper scenario; reference definition, reference).
    pub min_hypervolume: Option<f64>,
    /// Most acceptable collisions over the whole sweep.
    pub max_collisions: Option<usize>,
    /// Fewest acceptable Pareto policies.
    pub min_front_size: Option<usize>,
}

/// `onnx/metrics.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MetricsFile {
    /// Expectations on the paper scenario.
    pub paper: Option<Expectations>,
    /// Expectations on the reference scenario.
    pub reference: Option<Expectations>,
}

/// One line of the verdict.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Claim {
    /// What is claimed.
    pub claim: String,
    /// The figure measured.
    pub figure: String,
    /// Whether it holds.
    pub holds: bool,
    /// A failure of this claim is a regression (fails the command).
    pub regression_guard: bool,
}

/// Checks `report` (and `metrics`, if given); returns every claim.
pub fn check(report: &Report, metrics: Option<&MetricsFile>) -> Vec<Claim> {
    let mut claims = Vec::new();
    let mut claim = |claim: &str, figure: String, holds: bool, regression_guard: bool| {
        claims.push(Claim { claim: claim.to_string(), figure, holds, regression_guard })
    };
    let fmt = |v: Option<f64>| v.map_or_else(|| "n/a".to_string(), |v| format!("{v:.3}"));
    let fits = &report.fits;
    claim(
        "speed rises with ω (Spearman ρ > 0)",
        format!("ρ = {}", fmt(fits.spearman_speed_omega)),
        fits.spearman_speed_omega.is_some_and(|r| r > 0.0),
        false,
    );
    claim(
        "CO₂ rises with ω (Spearman ρ > 0)",
        format!("ρ = {}", fmt(fits.spearman_co2_omega)),
        fits.spearman_co2_omega.is_some_and(|r| r > 0.0),
        false,
    );
    let slope = fits.fairness_vs_omega.as_ref().map(|f| f.slope);
    claim(
        "Δ_F falls with ω (fit slope < 0)",
        format!("slope = {} s per unit ω", fmt(slope)),
        slope.is_some_and(|s| s < 0.0),
        false,
    );
    let collisions: usize = report.records.iter().map(|r| r.collisions).sum();
    let episodes: usize = report.records.iter().map(|r| r.episodes).sum();
    let (front, expectations) = match report.config.scenario {
        EvalScenario::Paper => (&report.fronts.paper, metrics.and_then(|m| m.paper.as_ref())),
        EvalScenario::Reference => (&report.fronts.reference, metrics.and_then(|m| m.reference.as_ref())),
    };
    if report.config.scenario == EvalScenario::Reference {
        let hv = report.fronts.reference.hypervolume;
        claim(
            "hypervolume above the reference's 13.67 ± 0.56",
            format!("HV = {hv:.3}"),
            hv > REFERENCE_HYPERVOLUME,
            false,
        );
        let per_1000 = if episodes > 0 { collisions as f64 * 1000.0 / episodes as f64 } else { f64::NAN };
        claim(
            "at most the reference's 8 crashes per 1000 episodes",
            format!("{per_1000:.1} per 1000 episodes ({collisions} in {episodes})"),
            per_1000 <= REFERENCE_CRASHES_PER_1000,
            false,
        );
    }
    let ordered = front.omegas.windows(2).all(|w| w[0] >= w[1]);
    claim(
        "Pareto policies ordered by ω (descending speed ⇒ descending ω)",
        format!("ω = {:?}", front.omegas),
        ordered,
        false,
    );
    if let Some(e) = expectations {
        if let Some(min) = e.min_hypervolume {
            claim(
                "hypervolume ≥ metrics.json",
                format!("{:.3} vs {min:.3}", front.hypervolume),
                front.hypervolume >= min,
                true,
            );
        }
        if let Some(max) = e.max_collisions {
            claim("collisions ≤ metrics.json", format!("{collisions} vs {max}"), collisions <= max, true);
        }
        if let Some(min) = e.min_front_size {
            claim(
                "front size ≥ metrics.json",
                format!("{} vs {min}", front.indices.len()),
                front.indices.len() >= min,
                true,
            );
        }
    }
    claims
}

/// Reads a report and, if the file exists, `metrics.json`; clear errors otherwise.
pub fn load(report: &Path, metrics: &Path) -> Result<(Report, Option<MetricsFile>), String> {
    let text = std::fs::read_to_string(report).map_err(|e| format!("{}: {e}", report.display()))?;
    let report_value: Report =
        serde_json::from_str(&text).map_err(|e| format!("{}: not an eval report: {e}", report.display()))?;
    let metrics_value = match std::fs::read_to_string(metrics) {
        Ok(text) => {
            Some(serde_json::from_str(&text).map_err(|e| format!("{}: not a metrics file: {e}", metrics.display()))?)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(format!("{}: {e}", metrics.display())),
    };
    Ok((report_value, metrics_value))
}
