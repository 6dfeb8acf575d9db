//! `sim-harness plot-training`: the Python trainer's evaluation logs (one CSV per seed) as curves over training
//! steps, each seed faint and the mean across seeds with a 95 % confidence band of the mean.
//!
//! A log is a CSV with a header; the columns `step`, `hypervolume`, `collisions` and `front_size` are found by
//! name (others are ignored), one row per evaluation. Cells are plain or double-quoted (no line breaks inside
//! quotes: the trainer writes numbers). Seeds may have evaluated at different steps: every seed's own curve is
//! drawn in full, while the mean and band are taken only at the steps that **every** log has (said in the
//! legend and on stderr when some steps are left out), so that each mean is over the same seeds.

use std::path::{Path, PathBuf};

use crate::pareto::t_quantile_975;
use crate::plots::{self, Series};

/// The columns a log must have.
pub const COLUMNS: [&str; 4] = ["step", "hypervolume", "collisions", "front_size"];

/// One seed's evaluations, in ascending step order.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainingLog {
    /// Where it was read from (its file stem names the seed in the plot).
    pub path: PathBuf,
    /// Training step of each evaluation.
    pub steps: Vec<f64>,
    /// Hypervolume at each.
    pub hypervolume: Vec<f64>,
    /// Collisions at each.
    pub collisions: Vec<f64>,
    /// Pareto front size at each.
    pub front_size: Vec<f64>,
}

impl TrainingLog {
    /// Reads and validates a log; errors name the file, and the line and column of a bad cell.
    pub fn read(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::parse(path, &text)
    }

    /// Parses a log's text (`path` only names it in errors). Cells such as `nan` parse (a gap in the curve);
    /// an empty or non-numeric cell is an error, as is a step logged twice.
    pub fn parse(path: &Path, text: &str) -> Result<Self, String> {
        let name = path.display();
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
        let Some((header_at, header)) = lines.next() else {
            return Err(format!("{name}: empty file (expected a header with {})", COLUMNS.join(", ")));
        };
        let header = split_csv(header).map_err(|e| format!("{name}:{}: {e}", header_at + 1))?;
        let mut index = [0usize; 4];
        for (slot, column) in index.iter_mut().zip(COLUMNS) {
            *slot = header
                .iter()
                .position(|h| h.trim() == column)
                .ok_or_else(|| format!("{name}: no `{column}` column (header has: {})", header.join(", ")))?;
        }
        let mut rows: Vec<(usize, [f64; 4])> = Vec::new();
        for (at, line) in lines {
            let line_no = at + 1;
            let cells = split_csv(line).map_err(|e| format!("{name}:{line_no}: {e}"))?;
            let mut row = [0.0; 4];
            for ((value, &i), column) in row.iter_mut().zip(&index).zip(COLUMNS) {
                let cell = cells.get(i).map(|c| c.trim()).ok_or_else(|| {
                    format!("{name}:{line_no}: {} cells, no `{column}` (column {})", cells.len(), i + 1)
                })?;
                *value = cell
                    .parse::<f64>()
                    .map_err(|_| format!("{name}:{line_no}: `{column}` is `{cell}`, not a number"))?;
            }
            if !(row[0].is_finite() && row[0] >= 0.0) {
                return Err(format!("{name}:{line_no}: `step` must be a finite number ≥ 0, got {}", row[0]));
            }
            rows.push((line_no, row));
        }
        if rows.is_empty() {
            return Err(format!("{name}: a header but no evaluations"));
        }
        // Stable: of two rows with one step, the earlier line comes first.
        rows.sort_by(|a, b| a.1[0].total_cmp(&b.1[0]));
        if let Some(w) = rows.windows(2).find(|w| w[0].1[0] == w[1].1[0]) {
            return Err(format!("{name}:{}: step {} already logged on line {}", w[1].0, w[1].1[0], w[0].0));
        }
        let column = |k: usize| rows.iter().map(|(_, r)| r[k]).collect::<Vec<f64>>();
        Ok(TrainingLog {
            path: path.to_path_buf(),
            steps: column(0),
            hypervolume: column(1),
            collisions: column(2),
            front_size: column(3),
        })
    }

    fn label(&self) -> String {
        self.path.file_stem().map_or_else(|| self.path.display().to_string(), |s| s.to_string_lossy().into_owned())
    }
}

/// Splits one CSV line into cells; a double-quoted cell may hold commas and `""` for a quote.
fn split_csv(line: &str) -> Result<Vec<String>, String> {
    let mut cells = Vec::new();
    let mut cell = String::new();
    let mut chars = line.trim_end_matches('\r').chars().peekable();
    let mut quoted = false;
    while let Some(c) = chars.next() {
        match (quoted, c) {
            (true, '"') if chars.peek() == Some(&'"') => {
                chars.next();
                cell.push('"');
            }
            (true, '"') => quoted = false,
            (false, '"') if cell.trim().is_empty() => {
                cell.clear();
                quoted = true;
            }
            (false, ',') => cells.push(std::mem::take(&mut cell)),
            _ => cell.push(c),
        }
    }
    if quoted {
        return Err("unterminated quoted cell".into());
    }
    cells.push(cell);
    Ok(cells)
}

/// Mean across seeds, with the 95 % confidence band of the mean, at the steps every seed logged or on a
/// grid of steps each seed's curve is interpolated onto.
#[derive(Clone, Debug, PartialEq)]
pub struct SeedSummary {
    /// Steps of the summary, ascending.
    pub steps: Vec<f64>,
    /// Mean over seeds at each.
    pub mean: Vec<f64>,
    /// Half-width `t(0.975, n − 1) · s / √n` at each; empty with one seed.
    pub half_width: Vec<f64>,
}

/// Where the seeds are compared.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Alignment {
    /// At the steps every log has.
    SharedSteps,
    /// At multiples of this many steps up to the shortest log's last evaluation, each log linearly
    /// interpolated between its two neighbouring evaluations (the trainer evaluates after the first episode
    /// past each multiple of 5 000, so two seeds rarely share a step).
    Grid(f64),
}

/// `log`'s value at `step` by linear interpolation (its steps ascend), `None` outside its range.
fn interpolate(steps: &[f64], values: &[f64], step: f64) -> Option<f64> {
    let after = steps.iter().position(|&s| s >= step)?;
    if steps[after] == step {
        return Some(values[after]);
    }
    let before = after.checked_sub(1)?;
    let t = (step - steps[before]) / (steps[after] - steps[before]);
    Some(values[before] + t * (values[after] - values[before]))
}

/// Summarises `values(log)` over `logs` (none when they have no step in common).
pub fn summarise(logs: &[TrainingLog], values: fn(&TrainingLog) -> &[f64], alignment: Alignment) -> SeedSummary {
    let steps: Vec<f64> = match (logs.split_first(), alignment) {
        (None, _) => Vec::new(),
        (Some((first, rest)), Alignment::SharedSteps) => {
            first.steps.iter().copied().filter(|s| rest.iter().all(|l| l.steps.contains(s))).collect()
        }
        (Some(_), Alignment::Grid(every)) => {
            let start = logs.iter().map(|l| l.steps[0]).fold(f64::NEG_INFINITY, f64::max);
            let end = logs.iter().map(|l| l.steps[l.steps.len() - 1]).fold(f64::INFINITY, f64::min);
            let first = (start / every).ceil() as i64;
            let last = (end / every).floor() as i64;
            (first..=last).map(|k| k as f64 * every).collect()
        }
    };
    let n = logs.len();
    let mut summary = SeedSummary { steps: Vec::new(), mean: Vec::new(), half_width: Vec::new() };
    for step in steps {
        let samples: Vec<f64> = logs.iter().filter_map(|l| interpolate(&l.steps, values(l), step)).collect();
        if samples.len() != n {
            continue;
        }
        let mean = samples.iter().sum::<f64>() / n as f64;
        summary.steps.push(step);
        summary.mean.push(mean);
        if n > 1 {
            let var = samples.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            summary.half_width.push(t_quantile_975(n - 1) * var.sqrt() / (n as f64).sqrt());
        }
    }
    summary
}

/// The grid for logs that do not share their steps: the median spacing of their evaluations, rounded to the
/// nearest of 1, 2, 2.5 and 5 times a power of ten (5 000 for the trainer's schedule).
pub fn default_grid(logs: &[TrainingLog]) -> f64 {
    let mut gaps: Vec<f64> = logs.iter().flat_map(|l| l.steps.windows(2).map(|w| w[1] - w[0])).collect();
    gaps.sort_by(f64::total_cmp);
    let Some(&median) = gaps.get(gaps.len() / 2) else { return 1.0 };
    let decade = 10f64.powi(median.log10().floor() as i32);
    let nice = [1.0, 2.0, 2.5, 5.0, 10.0].map(|m| m * decade);
    let closest = nice.iter().copied().min_by(|a, b| (a / median).ln().abs().total_cmp(&(b / median).ln().abs()));
    closest.unwrap_or(median).max(1.0)
}

/// What [`plot_training`] did.
#[derive(Clone, Debug)]
pub struct TrainingPlots {
    /// The SVG files written.
    pub written: Vec<PathBuf>,
    /// What the user should know about the data (e.g. steps left out of the mean).
    pub notes: Vec<String>,
    /// The logs read.
    pub logs: Vec<TrainingLog>,
}

/// Reads the logs and writes `out/training_hypervolume.svg` and `out/training_crashes.svg` (atomically).
pub fn plot_training(logs: &[PathBuf], grid: Option<f64>, out: &Path) -> Result<TrainingPlots, String> {
    if logs.is_empty() {
        return Err("plot-training needs at least one --log".into());
    }
    if let Some(g) = grid
        && !(g.is_finite() && g > 0.0)
    {
        return Err(format!("--grid must be a positive number of steps, got {g}"));
    }
    let logs: Vec<TrainingLog> = logs.iter().map(|p| TrainingLog::read(p)).collect::<Result<_, _>>()?;
    let n = logs.len();
    let shared = summarise(&logs, |l| &l.hypervolume, Alignment::SharedSteps).steps.len();
    let mut notes = Vec::new();
    let alignment = match grid {
        Some(g) => Alignment::Grid(g),
        None if logs.iter().all(|l| l.steps.len() == shared) => Alignment::SharedSteps,
        None => Alignment::Grid(default_grid(&logs)),
    };
    if let Alignment::Grid(g) = alignment {
        notes.push(format!(
            "the logs do not share all their steps: each is interpolated linearly onto multiples of {g} steps for \
             the mean (--grid sets the spacing)"
        ));
    }
    let points = summarise(&logs, |l| &l.hypervolume, alignment).steps.len();
    if points == 0 {
        notes.push("no step is covered by every log: only the seeds' own curves are drawn, no mean".into());
    }
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    // Legend entries are cut at 26 characters: keep these short.
    let seeds = if n == 1 { "1 seed".to_string() } else { format!("{n} seeds") };
    let band_label = (n > 1).then(|| format!("95 % CI of mean, t({} dof)", n - 1));
    let label = match alignment {
        _ if n == 1 => "mean (1 seed: no band)".to_string(),
        Alignment::SharedSteps => format!("mean of {n} seeds"),
        Alignment::Grid(g) => format!("mean of {n}, {g}-step grid"),
    };
    let mut written = Vec::new();
    for (file, title, y_label, values) in [
        (
            "training_hypervolume.svg",
            "Hypervolume of the Pareto front during training",
            "hypervolume",
            (|l: &TrainingLog| &l.hypervolume[..]) as fn(&TrainingLog) -> &[f64],
        ),
        ("training_crashes.svg", "Collisions at each training evaluation", "collisions", |l| &l.collisions[..]),
    ] {
        let runs: Vec<Series> = logs
            .iter()
            .map(|l| Series { label: l.label(), xs: l.steps.clone(), mean: values(l).to_vec(), lo: vec![], hi: vec![] })
            .collect();
        let s = summarise(&logs, values, alignment);
        let summary = Series {
            label: label.clone(),
            // Both quantities are counts or areas: a band below 0 (a t(1) band is ±12.7 standard errors)
            // would only flatten the curves.
            lo: s.mean.iter().zip(&s.half_width).map(|(m, h)| (m - h).max(0.0)).collect(),
            hi: s.mean.iter().zip(&s.half_width).map(|(m, h)| m + h).collect(),
            xs: s.steps,
            mean: s.mean,
        };
        let svg = plots::runs_svg(title, "training step", y_label, &runs, &seeds, &summary, band_label.as_deref());
        let path = out.join(file);
        plots::write_svg(&path, &svg).map_err(|e| format!("writing {}: {e}", path.display()))?;
        written.push(path);
    }
    Ok(TrainingPlots { written, notes, logs })
}
