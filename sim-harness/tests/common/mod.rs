//! What several test files share: running the built `sim-harness` binary.

use std::process::Command;

/// Runs `sim-harness args` from the repository root, as the README runs it (default paths such as
/// `onnx/metrics.json` are relative to it); returns the exit code and stderr followed by stdout.
pub fn harness(args: &[&str]) -> (i32, String) {
    let output = Command::new(env!("CARGO_BIN_EXE_sim-harness"))
        .args(args)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .output()
        .expect("binary runs");
    let text = String::from_utf8_lossy(&output.stderr).into_owned() + &String::from_utf8_lossy(&output.stdout);
    (output.status.code().unwrap_or(-1), text)
}
