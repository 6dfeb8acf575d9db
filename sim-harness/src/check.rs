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
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_hypervolume: Option<f64>,
    /// Most acceptable collisions over the whole sweep.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_collisions: Option<usize>,
    /// Fewest acceptable Pareto policies.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_front_size: Option<usize>,
    /// The sweep the expectations were measured on: hypervolume and collisions grow with the simulated time,
    /// so `check` says when a report ran another sweep (the guards are then not comparable).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measured_on: Option<Sweep>,
}

/// What makes two sweeps' hypervolumes and collision counts comparable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sweep {
    /// Number of ω values.
    pub omegas: usize,
    /// Episodes per ω.
    pub episodes: usize,
    /// Simulated seconds per run (paper scenario).
    pub duration_s: f64,
    /// Experiment seed.
    pub seed: u64,
    /// Safety shield on.
    pub shield: bool,
}

impl Sweep {
    /// The sweep `report` ran.
    pub fn of(report: &Report) -> Self {
        let c = &report.config;
        let duration_s = if c.scenario == EvalScenario::Paper { c.duration_s } else { 0.0 };
        Sweep { omegas: c.omegas, episodes: c.episodes_per_omega(), duration_s, seed: c.seed, shield: c.shield }
    }
}

/// `onnx/metrics.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MetricsFile {
    /// Expectations on the paper scenario.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paper: Option<Expectations>,
    /// Expectations on the reference scenario.
    #[serde(default, skip_serializing_if = "Option::is_none")]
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

/// `check --json`: the verdict as one JSON document, for a notebook or a sweep script.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Verdict {
    /// The report checked.
    pub report: String,
    /// The expectations file checked against.
    pub metrics: String,
    /// Whether that file exists (without it, only claims and reference numbers are checked).
    pub metrics_found: bool,
    /// Every claim, in the order the text output lists them.
    pub claims: Vec<Claim>,
    /// Regression guards that fail (the command exits 3 when there is any).
    pub regressions: usize,
}

impl Verdict {
    /// The verdict on `claims` (from [`check`]) of `report` against `metrics`.
    pub fn new(report: &Path, metrics: &Path, metrics_found: bool, claims: Vec<Claim>) -> Self {
        let regressions = claims.iter().filter(|c| c.regression_guard && !c.holds).count();
        Verdict {
            report: report.display().to_string(),
            metrics: metrics.display().to_string(),
            metrics_found,
            claims,
            regressions,
        }
    }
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
        if let Some(measured) = &e.measured_on {
            let ran = Sweep::of(report);
            let describe = |s: &Sweep| {
                format!(
                    "{} ω × {} episode(s), {} s, seed {}, shield {}",
                    s.omegas,
                    s.episodes,
                    s.duration_s,
                    s.seed,
                    if s.shield { "on" } else { "off" }
                )
            };
            let (same, figure) = if ran == *measured {
                (true, describe(&ran))
            } else {
                (false, format!("{} vs {}: the guards below compare unlike runs", describe(&ran), describe(measured)))
            };
            claim("same sweep as metrics.json", figure, same, false);
        }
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

/// Margin of [`Expectations::from_report`]'s hypervolume floor: 95 % of the measured value. The sweep is
/// deterministic for one build, seed and SUMO version, so the margin only has to absorb legitimate drift
/// (another SUMO release, float differences between platforms or backends), which moves the hypervolume by far
/// less than 5 %, while a policy or shield regression moves it by more.
pub const HYPERVOLUME_MARGIN: f64 = 0.95;
/// Collisions allowed above the measured count: one or two events can come and go with the same drift (every
/// committed run has one collision, see the README), whereas a shield regression adds about ten per run.
pub const COLLISION_SLACK: usize = 2;
/// Pareto policies allowed fewer than measured: a policy whose point is nearly collinear with its neighbours
/// can leave the front through a tiny change; losing two means the trade-off itself has changed.
pub const FRONT_SIZE_SLACK: usize = 1;

impl Expectations {
    /// The expectations a report sets for later reports of the same scenario, with the margins above; the
    /// hypervolume floor is rounded down to 3 decimals to stay readable in the file.
    pub fn from_report(report: &Report) -> Self {
        let front = match report.config.scenario {
            EvalScenario::Paper => &report.fronts.paper,
            EvalScenario::Reference => &report.fronts.reference,
        };
        let collisions: usize = report.records.iter().map(|r| r.collisions).sum();
        let size = front.indices.len();
        Expectations {
            min_hypervolume: Some((front.hypervolume * HYPERVOLUME_MARGIN * 1000.0).floor() / 1000.0)
                .filter(|hv| hv.is_finite()),
            max_collisions: Some(collisions + COLLISION_SLACK),
            // Never below one policy when the report had one: an empty front must still fail.
            min_front_size: Some(size.saturating_sub(FRONT_SIZE_SLACK).max(size.min(1))),
            measured_on: Some(Sweep::of(report)),
        }
    }
}

/// Sets the expectations of `report`'s scenario in the metrics file at `path` from `report`, keeping the other
/// scenario's entry, and writes it atomically; returns what the file now holds. A file that exists but is not
/// a metrics file is an error rather than overwritten (it may be someone's edit).
pub fn write_metrics(path: &Path, report: &Report) -> Result<MetricsFile, String> {
    let mut file = match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map_err(|e| format!("{}: not a metrics file ({e}); fix or remove it first", path.display()))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => MetricsFile::default(),
        Err(e) => return Err(format!("{}: {e}", path.display())),
    };
    let expectations = Some(Expectations::from_report(report));
    match report.config.scenario {
        EvalScenario::Paper => file.paper = expectations,
        EvalScenario::Reference => file.reference = expectations,
    }
    let json = serde_json::to_string_pretty(&file).map_err(|e| e.to_string())? + "\n";
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    rsu_runtime::onnx::write_atomically(path, json.as_bytes())
        .map_err(|e| format!("writing {}: {e}", path.display()))?;
    Ok(file)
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
