//! `plot-training`: the trainer's per-seed evaluation logs as curves with the mean and its 95 % band.

use std::path::PathBuf;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    /// A training log; repeat for each seed.
    #[arg(long = "log", required = true)]
    logs: Vec<PathBuf>,
    /// Steps between the points of the mean when the logs do not share their steps (each log is
    /// interpolated onto them) [default: the median spacing of the evaluations, to 2 digits].
    #[arg(long)]
    grid: Option<f64>,
    /// Output folder.
    #[arg(long, default_value = "results/training")]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<(), String> {
    let Args { logs, grid, out } = args;
    let plots = sim_harness::training::plot_training(&logs, grid, &out)?;
    for note in &plots.notes {
        eprintln!("note: {note}");
    }
    for log in &plots.logs {
        let last = log.steps.len() - 1;
        println!(
            "{}: {} evaluations, last at step {}: hypervolume {:.4}, {} collisions, front size {}",
            log.path.display(),
            log.steps.len(),
            log.steps[last],
            log.hypervolume[last],
            log.collisions[last],
            log.front_size[last]
        );
    }
    for path in &plots.written {
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
