//! The command line: bad arguments and bad model files give a clear error and a non-zero exit, never a
//! panic or a hang.

mod common;

use common::harness;

fn temp(name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("rsu-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn missing_and_corrupt_models_are_named() {
    let scene = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/two_vehicle_crossing.json");
    let (code, text) = harness(&["infer", "--model", "/nonexistent/model.onnx", "--scene", scene]);
    assert_eq!(code, 1);
    assert!(text.contains("/nonexistent/model.onnx") && !text.contains("panicked"), "{text}");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../onnx/pareto.onnx");
    let bytes = std::fs::read(model).unwrap();
    let corrupt = temp("corrupt.onnx", &bytes[..bytes.len() / 2]);
    for backend in ["native", "tract"] {
        let (code, text) =
            harness(&["infer", "--model", corrupt.to_str().unwrap(), "--scene", scene, "--backend", backend]);
        assert_eq!(code, 1, "{backend}: {text}");
        assert!(text.contains("corrupt.onnx") && !text.contains("panicked"), "{backend}: {text}");
    }
    let (code, text) = harness(&["run", "--model", corrupt.to_str().unwrap(), "--duration", "5"]);
    assert_eq!(code, 1);
    assert!(text.contains("corrupt.onnx"), "{text}");
}

#[test]
fn the_exit_statuses_are_distinct_and_listed_in_the_help() {
    let (code, help) = harness(&["--help"]);
    assert_eq!(code, 0);
    for line in ["0  success", "1  an error", "2  a bad command line", "3  check:", "4  select:", "ω = 1 drives"] {
        assert!(help.contains(line), "--help lacks {line:?}: {help}");
    }
    assert_eq!(harness(&["run", "--no-such-flag"]).0, 2, "a bad command line");
    assert_eq!(harness(&["run", "--omega", "1.5"]).0, 1, "a bad value the command refuses");
    let report = concat!(env!("CARGO_MANIFEST_DIR"), "/figures/report.json");
    assert_eq!(harness(&["select", "--report", report, "--max-co2", "0.01", "--min-speed", "1"]).0, 4);
    // The committed report passes its guards; claims are only required when asked for.
    assert_eq!(harness(&["check", "--report", report]).0, 0);
    assert_eq!(harness(&["check", "--report", report, "--require-claims"]).0, 0, "every claim holds on it");
}

#[test]
fn out_of_range_arguments_are_refused() {
    for (args, needle) in [
        (vec!["run", "--omega", "1.5"], "--omega"),
        (vec!["run", "--duration=-3"], "--duration must be"),
        (vec!["run", "--duration", "-5"], "--duration must be"),
        (vec!["eval", "--duration", "-5"], "--duration must be"),
        (vec!["baselines", "--duration", "-5"], "--duration must be"),
        (vec!["run", "--backend", "gpu"], "gpu"),
        (vec!["eval", "--omegas", "0"], "at least one ω"),
        (vec!["run", "--demand", "0"], "--demand must be a positive number"),
        (vec!["run", "--demand", "NaN"], "--demand must be a positive number"),
        (vec!["eval", "--demand=-600"], "--demand must be a positive number"),
        (vec!["eval", "--scenario", "reference", "--demand", "2400"], "--demand applies to the paper scenario"),
        (vec!["baselines", "--demand", "-5"], "--demand must be a positive number"),
        (vec!["baselines", "--demand=-5"], "--demand must be a positive number"),
        (vec!["baselines", "--demand", "0"], "--demand must be a positive number"),
        (vec!["baselines", "--demand", "nan"], "--demand must be a positive number"),
        (vec!["baselines", "--demand", "inf"], "--demand must be a positive number"),
        (vec!["baselines", "--duration", "0"], "--duration must be"),
        (vec!["nonsense"], "nonsense"),
    ] {
        let (code, text) = harness(&args);
        assert_ne!(code, 0, "{args:?} succeeded: {text}");
        assert!(text.contains(needle) && !text.contains("panicked"), "{args:?}: {text}");
    }
}

#[test]
fn scene_files_are_validated() {
    let bad = temp("bad-scene.json", br#"{"omega": 0.5, "reports": [{"vehicle_id": 1}]}"#);
    let (code, text) = harness(&["infer", "--scene", bad.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(text.contains("not a scene"), "{text}");
}

/// `--gui` needs a display only once SUMO starts, so its argument handling is checked up to that point: the
/// note that GUI sweeps run one job at a time, and the same errors as without it.
#[test]
fn eval_gui_runs_sequentially_and_validates_first() {
    let (code, text) = harness(&["eval", "--gui", "--jobs", "3", "--model", "/nonexistent/model.onnx"]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("one at a time") && text.contains("--jobs 3 ignored"), "{text}");
    assert!(text.contains("/nonexistent/model.onnx") && !text.contains("panicked"), "{text}");
    let (code, text) = harness(&["eval", "--gui", "--omegas", "0"]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("at least one ω") && !text.contains("--jobs"), "{text}");
    let (code, text) = harness(&["eval", "--gui", "--backend", "tract", "--duration=-1"]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("duration must be"), "{text}");
    let (code, text) = harness(&["eval", "--help"]);
    assert_eq!(code, 0, "{text}");
    for flag in ["--gui", "--seed", "--backend", "--shield", "--model", "--scenario", "--duration", "--jobs"] {
        assert!(text.contains(flag), "eval --help lacks {flag}: {text}");
    }
}

/// Writes a copy of `onnx/pareto.onnx` edited with the `onnx` package of the project's `.venv` (setup.sh
/// installs it): a valid ONNX model that breaks the tensor contract in one place.
fn wrong_shaped(name: &str, edit: &str) -> std::path::PathBuf {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let python = std::path::Path::new(root).join(".venv/bin/python");
    assert!(python.is_file(), "{} is missing: run scripts/setup.sh", python.display());
    let out = temp(name, b"");
    let script = format!(
        "import onnx, numpy as np\nfrom onnx import numpy_helper\nm = onnx.load('onnx/pareto.onnx')\ng = m.graph\n\
         {edit}\nonnx.checker.check_model(m)\nonnx.save(m, {:?})\n",
        out.to_str().unwrap()
    );
    let status = std::process::Command::new(&python).args(["-c", &script]).current_dir(root).status().unwrap();
    assert!(status.success(), "writing {name} with {}", python.display());
    out
}

#[test]
fn wrong_shaped_models_are_refused_before_sumo_starts() {
    let replace = |tensor: &str, shape: &str| {
        format!(
            "i = [t.name for t in g.initializer].index('{tensor}')\n\
             g.initializer[i].CopyFrom(numpy_helper.from_array(np.zeros({shape}, np.float32), '{tensor}'))"
        )
    };
    let cases = [
        // Broadcastable: tract alone would run it, silently wrong.
        ("bias.onnx", replace("head.bias", "[1]"), "parameter head.bias has shape [1], the contract says [64]"),
        (
            "weight.onnx",
            replace("node_encoder.weight", "[64, 5]"),
            "parameter node_encoder.weight has shape [64, 5], the contract says [64, 4]",
        ),
        (
            "input.onnx",
            "[i for i in g.input if i.name == 'node_features'][0].type.tensor_type.shape.dim[2].dim_value = 5".into(),
            "input node_features has shape [1, 32, 5], the contract says [1, 32, 4]",
        ),
        (
            "output.onnx",
            "g.output[0].type.tensor_type.shape.dim[1].dim_value = 16".into(),
            "output acceleration has shape [1, 16], the contract says [1, 32]",
        ),
    ];
    for (name, edit, needle) in cases {
        let model = wrong_shaped(name, &edit);
        let out = model.with_extension("out");
        for backend in ["native", "tract"] {
            for command in ["run", "eval"] {
                let args =
                    [command, "--model", model.to_str().unwrap(), "--backend", backend, "--out", out.to_str().unwrap()];
                let (code, text) = harness(&args);
                assert_eq!(code, 1, "{args:?}: {text}");
                assert!(text.contains(name) && text.contains(needle) && !text.contains("panicked"), "{args:?}: {text}");
                assert!(!out.exists(), "{args:?}: output (and SUMO's folder) created before the model was checked");
            }
        }
    }
}

#[test]
fn an_untrained_model_is_said_to_be_one() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../onnx/pareto.onnx");
    let out = std::env::temp_dir().join(format!("rsu-cli-untrained-{}", std::process::id()));
    let (code, text) = harness(&["run", "--model", model, "--duration", "2", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    let untrained = text.contains("untrained, seeded initialisation");
    // The warning follows the shipped model's metadata: present exactly while it is the seeded initialisation.
    let bytes = std::fs::read(model).unwrap();
    let seeded = bytes.windows(b"seeded-init".len()).any(|w| w == b"seeded-init");
    assert_eq!(untrained, seeded, "{text}");
    let _ = std::fs::remove_dir_all(out);
}

/// `serve --gui` runs sumo-gui over TraCI; with libsumo (no GUI) it is refused before anything starts.
#[test]
fn serve_gui_needs_traci() {
    let (code, text) = harness(&["serve", "--stdio", "--gui", "--sumo", "libsumo"]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("--gui needs --sumo traci") && !text.contains("panicked"), "{text}");
    let (code, text) = harness(&["serve", "--help"]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("--gui") && text.contains("sumo-gui"), "{text}");
}

/// `infer`'s JSON output (stdout alone) for `model` on the two-vehicle scene.
fn infer_json(model: &std::path::Path, backend: &str) -> serde_json::Value {
    let scene = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/two_vehicle_crossing.json");
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_sim-harness"))
        .args(["infer", "--scene", scene, "--backend", backend, "--model"])
        .arg(model)
        .output()
        .expect("binary runs");
    assert!(output.status.success(), "{backend}: {}", String::from_utf8_lossy(&output.stderr));
    serde_json::from_slice(&output.stdout).expect("infer prints JSON")
}

/// A file the Python exporter writes now (ModelProto `domain`, `model_version` and `doc_string` besides the
/// `rsu.*` keys) loads in both backends, and with the committed model's weights gives its actions.
#[test]
fn a_fresh_export_with_the_onnx_model_fields_loads_in_both_backends() {
    let root = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    let python = root.join(".venv/bin/python");
    assert!(python.is_file(), "{} is missing: run scripts/setup.sh", python.display());
    let dir = std::env::temp_dir().join(format!("rsu-cli-fresh-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let fresh = dir.join("fresh.onnx");
    let output = std::process::Command::new(&python)
        .args(["-m", "model_export.export", "--checkpoint", "onnx/pareto.onnx", "--out"])
        .arg(&fresh)
        .arg("--golden-scenes")
        .arg(dir.join("absent.json"))
        .arg("--golden-out")
        .arg(dir.join("outputs.json"))
        .env("PYTHONPATH", root.join("model-export")) // this checkout's exporter, whatever .venv has installed
        .current_dir(root)
        .output()
        .unwrap();
    assert!(output.status.success(), "export: {}", String::from_utf8_lossy(&output.stderr));
    let bytes = std::fs::read(&fresh).unwrap();
    let has = |needle: &[u8]| bytes.windows(needle.len()).any(|w| w == needle);
    assert!(has(b"Tensor contract version 1") && has(b"R_omega = omega * R_eff"), "no doc_string in the export");
    let committed = root.join("onnx/pareto.onnx");
    for backend in ["native", "tract"] {
        let (new, old) = (infer_json(&fresh, backend), infer_json(&committed, backend));
        assert_eq!(new["actions"], old["actions"], "{backend}");
        assert!(new["actions"].as_array().is_some_and(|a| !a.is_empty()), "{backend}: {new}");
    }
    let _ = std::fs::remove_dir_all(dir);
}
