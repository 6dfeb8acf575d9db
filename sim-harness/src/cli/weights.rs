//! `weights`: the native runtime's weight blob from an ONNX file.

use std::path::PathBuf;

use rsu_runtime::onnx::{OnnxFile, write_atomically};

use super::args::ModelArg;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelArg,
    /// Blob to write.
    #[arg(long, default_value = "onnx/pareto.weights")]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<(), String> {
    let Args { model: ModelArg { model }, out } = args;
    let file = OnnxFile::read(&model).map_err(|e| format!("{}: {e}", model.display()))?;
    let weights = file.weights().map_err(|e| format!("{}: {e}", model.display()))?;
    let contract: u8 = file.number("rsu.contract_version").map_err(|e| e.to_string())?;
    let blob = weights.to_blob(contract);
    write_atomically(&out, &blob).map_err(|e| format!("writing {}: {e}", out.display()))?;
    eprintln!("wrote {} ({} bytes) from {}", out.display(), blob.len(), model.display());
    Ok(())
}
