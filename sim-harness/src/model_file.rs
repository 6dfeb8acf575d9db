//! The model file checked against the tensor contract (`onnx/README.md`) before any SUMO starts, alike for
//! both backends.
//!
//! [`OnnxFile::parse`] checks the contract version, the slot count and the input and output names; the native
//! backend then checks every parameter's shape ([`OnnxFile::weights`]). tract alone checks neither the
//! parameters (a bias of shape `[1]` where the contract says `[64]` broadcasts and runs, silently wrong) nor
//! the declared input shapes (it pins them to the contract's). [`check_contract`] adds both, so a
//! wrong-shaped file is refused with what is wrong, whichever backend runs it.

use std::collections::BTreeMap;
use std::path::Path;

use rsu_runtime::graph::N_MAX;
use rsu_runtime::onnx::OnnxFile;
use rsu_runtime::tensor::{DenseInputs, OUTPUT_NAME};

/// ONNX `TensorProto.DataType` of float32, as prost's `Debug` names it (and its number).
const ONNX_FLOAT: [&str; 2] = ["Float", "1"];

/// One dimension of a declared shape.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Dim {
    /// A fixed size.
    Fixed(i64),
    /// A named (symbolic) or unset size: accepted, the runtime fixes it.
    Free,
}

/// Element type and dimensions of a declared graph input or output, `None` where the file declares no
/// tensor type.
///
/// The generated protobuf types of tract-onnx cannot be named from this crate (tract-onnx is not one of its
/// dependencies), so the shape is read from their derived `Debug` text: `elem_type: Float` and, per
/// `Dimension { .. }`, `DimValue(N)` or `DimParam("..")`, the names of ONNX's own schema. The tests hold the
/// reading to real files written with the `onnx` package.
pub fn declared_shape(debug: &str) -> Option<(String, Vec<Dim>)> {
    let elem = debug.split("elem_type: ").nth(1)?;
    let elem = elem.split(|c: char| !c.is_ascii_alphanumeric() && c != '-').next().filter(|e| !e.is_empty())?;
    let dims = debug
        .split("Dimension {")
        .skip(1)
        .map(|segment| {
            segment
                .split_once("value: Some(DimValue(")
                .and_then(|(_, v)| v.split(')').next())
                .and_then(|v| v.trim().parse().ok())
                .map_or(Dim::Free, Dim::Fixed)
        })
        .collect();
    Some((elem.to_string(), dims))
}

fn shape_text(dims: &[Dim]) -> String {
    let parts: Vec<String> = dims
        .iter()
        .map(|d| match d {
            Dim::Fixed(n) => n.to_string(),
            Dim::Free => "?".into(),
        })
        .collect();
    format!("[{}]", parts.join(", "))
}

/// Whether `declared` fits `contract` (same rank, every fixed size equal).
fn fits(declared: &[Dim], contract: &[usize]) -> bool {
    declared.len() == contract.len()
        && declared.iter().zip(contract).all(|(d, &c)| match d {
            Dim::Fixed(n) => usize::try_from(*n).is_ok_and(|n| n == c),
            Dim::Free => true,
        })
}

/// Checks an already parsed file: every parameter's name, type and shape, and the declared shape and
/// element type of every input and of the output.
pub fn check_file(file: &OnnxFile) -> Result<(), String> {
    file.weights().map_err(|e| e.to_string())?;
    let graph = file.proto.graph.as_ref().ok_or("not a readable ONNX model: no graph")?;
    let mut expected: Vec<(String, Vec<usize>)> = Vec::new();
    let dense = Box::new(DenseInputs::<N_MAX>::new());
    dense.for_each_input(|name, shape, _| expected.push((name.into(), shape.into())));
    expected.push((OUTPUT_NAME.into(), vec![1, N_MAX]));
    for (name, contract) in &expected {
        let declared = graph.input.iter().chain(&graph.output).find(|v| v.name == *name);
        let Some(declared) = declared else { continue };
        let kind = if name == OUTPUT_NAME { "output" } else { "input" };
        let Some(t) = declared.r#type.as_ref() else { continue };
        let Some((elem, dims)) = declared_shape(&format!("{t:?}")) else { continue };
        if !ONNX_FLOAT.contains(&elem.as_str()) {
            return Err(format!(
                "ONNX model does not follow the tensor contract: {kind} {name} has element type {elem}, the \
                 contract says float32"
            ));
        }
        if !fits(&dims, contract) {
            return Err(format!(
                "ONNX model does not follow the tensor contract: {kind} {name} has shape {}, the contract says \
                 {contract:?}",
                shape_text(&dims)
            ));
        }
    }
    Ok(())
}

/// Reads `path` and checks it against the contract ([`check_file`]); errors name the file.
pub fn check_contract(path: &Path) -> Result<OnnxFile, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    check_contract_of(path, &bytes)
}

/// [`check_contract`] on `bytes` already read from `path` (errors name `path`).
pub fn check_contract_of(path: &Path, bytes: &[u8]) -> Result<OnnxFile, String> {
    let named = |e: String| format!("{}: {e}", path.display());
    let file = OnnxFile::parse(bytes).map_err(|e| named(e.to_string()))?;
    check_file(&file).map_err(named)?;
    Ok(file)
}

/// The `rsu.source` value of a model that was never trained (`model_export.contract.SOURCE_SEEDED_INIT`).
pub const SOURCE_SEEDED_INIT: &str = "seeded-init";

/// What a person running `scenario` with a model of this metadata should be told: an untrained model
/// (`rsu.source = seeded-init`), or a model trained on another scenario (`rsu.train.scenario`). Empty when
/// neither holds.
pub fn provenance_warnings(metadata: &BTreeMap<String, String>, scenario: &str) -> Vec<String> {
    let mut warnings = Vec::new();
    if metadata.get("rsu.source").map(String::as_str) == Some(SOURCE_SEEDED_INIT) {
        warnings.push(format!(
            "the model is an untrained, seeded initialisation (rsu.source = {SOURCE_SEEDED_INIT}): its advice is \
             not a learned policy"
        ));
    }
    if let Some(trained) = metadata.get("rsu.train.scenario").filter(|t| t.as_str() != scenario) {
        warnings.push(format!("the model was trained on the {trained} scenario; this runs the {scenario} scenario"));
    }
    warnings
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_untrained_or_foreign_model_is_named() {
        let meta = |pairs: &[(&str, &str)]| -> BTreeMap<String, String> {
            pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
        };
        let untrained = provenance_warnings(&meta(&[("rsu.source", "seeded-init")]), "paper");
        assert_eq!(untrained.len(), 1);
        assert!(untrained[0].contains("untrained"), "{untrained:?}");
        let trained = meta(&[("rsu.source", "train:paper:seed1:step5000"), ("rsu.train.scenario", "paper")]);
        assert!(provenance_warnings(&trained, "paper").is_empty());
        let foreign = provenance_warnings(&trained, "reference");
        assert_eq!(foreign, ["the model was trained on the paper scenario; this runs the reference scenario"]);
        // An in-training export names no scenario key: nothing to say.
        assert!(provenance_warnings(&meta(&[("rsu.source", "train:paper:seed1:step0")]), "reference").is_empty());
        // The shipped file's own metadata is read the same way.
        let shipped = check_contract(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/pareto.onnx")).unwrap();
        let untrained_shipped = shipped.metadata.get("rsu.source").map(String::as_str) == Some(SOURCE_SEEDED_INIT);
        assert_eq!(!provenance_warnings(&shipped.metadata, "paper").is_empty(), untrained_shipped);
    }

    #[test]
    fn the_shipped_model_follows_the_contract() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/pareto.onnx");
        let file = check_contract(&path).unwrap();
        let graph = file.proto.graph.as_ref().unwrap();
        let input = graph.input.iter().find(|i| i.name == "adjacency").unwrap();
        let (elem, dims) = declared_shape(&format!("{:?}", input.r#type.as_ref().unwrap())).unwrap();
        assert_eq!(elem, "Float");
        assert_eq!(dims, [1, 8, 32, 32].map(Dim::Fixed));
    }

    #[test]
    fn symbolic_dimensions_are_free() {
        let debug = r#"TypeProto { denotation: "", value: Some(TensorType(Tensor { elem_type: 1, shape: Some(TensorShapeProto { dim: [Dimension { denotation: "", value: Some(DimParam("batch")) }, Dimension { denotation: "", value: None }, Dimension { denotation: "", value: Some(DimValue(4)) }] }) })) }"#;
        let (elem, dims) = declared_shape(debug).unwrap();
        assert_eq!((elem.as_str(), dims.clone()), ("1", vec![Dim::Free, Dim::Free, Dim::Fixed(4)]));
        assert!(fits(&dims, &[1, 32, 4]) && !fits(&dims, &[1, 32, 5]) && !fits(&dims, &[32, 4]));
    }
}
