//! `serve --stdio`: the closed loop as a learner's environment over the protocol of `PROTOCOL.md`.

use std::path::PathBuf;

use sim_harness::closed_loop::Coupling;

use super::args::SumoCoupling;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    /// Speak the protocol on stdin/stdout (the only transport).
    #[arg(long)]
    stdio: bool,
    /// Folder for the episodes' scenario files and SUMO output [default: a fresh temporary folder,
    /// removed at exit].
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Smallest acceleration an action may advise, m/s² (the exported actor's `rsu.a_min`).
    #[arg(long, default_value_t = -5.0, allow_negative_numbers = true)]
    a_min: f32,
    /// Largest acceleration an action may advise, m/s² (the exported actor's `rsu.a_max`).
    #[arg(long, default_value_t = 5.0, allow_negative_numbers = true)]
    a_max: f32,
    /// How to talk to SUMO, as for `run`: `traci` or `libsumo` (SUMO inside this process: a faster step and
    /// episode start; needs a build with `--features libsumo`; whatever SUMO prints on stdout is sent to
    /// stderr, away from the protocol).
    #[arg(long, value_enum, default_value_t = SumoCoupling::Traci)]
    sumo: SumoCoupling,
    /// Run every episode in sumo-gui (TraCI only), started at once and closed at each episode's end: how
    /// the Python env's `render_mode="human"` shows an episode.
    #[arg(long)]
    gui: bool,
}

pub fn run(args: Args) -> Result<(), String> {
    let Args { stdio, work_dir, a_min, a_max, sumo, gui } = args;
    if !stdio {
        return Err("serve: only --stdio is supported".into());
    }
    if !(a_min.is_finite() && a_max.is_finite() && a_min < 0.0 && a_max > 0.0) {
        return Err(format!("serve: bounds [{a_min}, {a_max}] must be finite with a_min < 0 < a_max"));
    }
    if gui && sumo == SumoCoupling::Libsumo {
        return Err("serve: --gui needs --sumo traci (libsumo has no GUI)".into());
    }
    let coupling = sumo.coupling();
    let output = serve_output(coupling)?;
    let temporary = work_dir.is_none();
    let work_dir =
        work_dir.unwrap_or_else(|| std::env::temp_dir().join(format!("sim-harness-serve-{}", std::process::id())));
    let options = sim_harness::serve::ServeOptions { work_dir: work_dir.clone(), a_min, a_max, coupling, gui };
    let mut input = std::io::stdin().lock();
    let mut output = std::io::BufWriter::new(output);
    let served = sim_harness::serve::serve(&mut input, &mut output, &options);
    if temporary {
        let _ = std::fs::remove_dir_all(&work_dir);
    }
    served?;
    Ok(())
}

/// Where `serve --stdio` writes its frames: stdout itself over TraCI (SUMO is a child with its own output), the
/// original stdout with descriptor 1 sent to stderr when SUMO runs in this process (`libsumo::divert_stdout`).
fn serve_output(coupling: Coupling) -> Result<Box<dyn std::io::Write>, String> {
    match coupling {
        Coupling::Traci => Ok(Box::new(std::io::stdout().lock())),
        #[cfg(feature = "libsumo")]
        Coupling::Libsumo => sumo_traci::libsumo::divert_stdout()
            .map(|file| Box::new(file) as Box<dyn std::io::Write>)
            .map_err(|e| format!("serve: diverting stdout away from the protocol: {e}")),
        #[cfg(not(feature = "libsumo"))]
        Coupling::Libsumo => Err(format!("serve: {}", sim_harness::closed_loop::LIBSUMO_NOT_BUILT)),
    }
}
