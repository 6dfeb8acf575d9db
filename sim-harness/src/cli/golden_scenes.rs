//! `golden-scenes`: the golden input scenes, built by the Rust graph builder.

use std::path::PathBuf;

use rsu_runtime::map::IntersectionMap;
use rsu_runtime::onnx::write_atomically;
use sim_harness::scenes;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    /// File to write.
    #[arg(long, default_value = "onnx/golden/scenes.json")]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<(), String> {
    let Args { out } = args;
    let golden = scenes::golden_scenes(&IntersectionMap::paper())?;
    let json = serde_json::to_string(&golden).map_err(|e| e.to_string())?;
    write_atomically(&out, json.as_bytes()).map_err(|e| format!("writing {}: {e}", out.display()))?;
    eprintln!("wrote {} scenes to {}", golden.scenes.len(), out.display());
    Ok(())
}
