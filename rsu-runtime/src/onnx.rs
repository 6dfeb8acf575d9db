//! Reading the exported ONNX file on std hosts: its contract metadata and its parameters.
//!
//! This is the host tool's half of "weights come from the ONNX file": every initializer named in
//! [`crate::weights::TENSORS`] is checked for name, type and shape and copied, matrices transposed into
//! column-major order, into an [`ActorWeights`] that serialises to the postcard blob.

use std::collections::BTreeMap;
use std::fmt;

use tract_onnx::pb::{ModelProto, TensorProto};
use tract_onnx::prelude::Framework;

use crate::tensor::{CONTRACT_VERSION, INPUT_NAMES, OUTPUT_NAME};
use crate::weights::{ActorWeights, BlobError, PARAM_COUNT, TENSORS};

/// Host-side weights.
pub type HostWeights = ActorWeights<Box<[f32; PARAM_COUNT]>>;

/// Why an ONNX file was rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum OnnxError {
    /// Not an ONNX protobuf.
    Parse(String),
    /// A metadata key is missing or unreadable.
    Metadata(String),
    /// The file follows another contract.
    Contract(String),
    /// A parameter the actor needs is not in the file.
    MissingInitializer(&'static str),
    /// A parameter has the wrong shape.
    Shape {
        /// Initializer name.
        name: &'static str,
        /// What the contract says.
        expected: Vec<usize>,
        /// What the file has.
        found: Vec<i64>,
    },
    /// A parameter is not float32 or its data is inconsistent.
    Data(&'static str),
    /// The weights are unusable (NaN, bounds).
    Weights(BlobError),
}

impl fmt::Display for OnnxError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OnnxError::Parse(e) => write!(f, "not a readable ONNX model: {e}"),
            OnnxError::Metadata(k) => write!(f, "ONNX metadata {k}"),
            OnnxError::Contract(e) => write!(f, "ONNX model does not follow the tensor contract: {e}"),
            OnnxError::MissingInitializer(n) => write!(f, "ONNX model lacks the parameter {n}"),
            OnnxError::Shape { name, expected, found } => {
                write!(f, "parameter {name} has shape {found:?}, the contract says {expected:?}")
            }
            OnnxError::Data(n) => write!(f, "parameter {n} is not float32 or its data length is wrong"),
            OnnxError::Weights(e) => write!(f, "parameters unusable: {e}"),
        }
    }
}

impl std::error::Error for OnnxError {}

/// A parsed ONNX file.
pub struct OnnxFile {
    /// The protobuf.
    pub proto: ModelProto,
    /// `metadata_props` as a map.
    pub metadata: BTreeMap<String, String>,
}

impl OnnxFile {
    /// Parses bytes and checks the contract: version, slot count, input and output names.
    pub fn parse(bytes: &[u8]) -> Result<Self, OnnxError> {
        let proto = tract_onnx::onnx()
            .proto_model_for_read(&mut std::io::Cursor::new(bytes))
            .map_err(|e| OnnxError::Parse(format!("{e:#}")))?;
        let metadata: BTreeMap<String, String> =
            proto.metadata_props.iter().map(|p| (p.key.clone(), p.value.clone())).collect();
        let file = Self { proto, metadata };
        let version: u32 = file.number("rsu.contract_version")?;
        if version != CONTRACT_VERSION {
            return Err(OnnxError::Contract(format!(
                "contract version {version}, this runtime speaks {CONTRACT_VERSION}"
            )));
        }
        let n_max: usize = file.number("rsu.n_max")?;
        if n_max != crate::graph::N_MAX {
            return Err(OnnxError::Contract(format!("{n_max} vehicle slots, the runtime has {}", crate::graph::N_MAX)));
        }
        let graph = file.proto.graph.as_ref().ok_or_else(|| OnnxError::Parse("no graph".into()))?;
        let inputs: Vec<&str> = graph
            .input
            .iter()
            .map(|i| i.name.as_str())
            .filter(|name| !graph.initializer.iter().any(|t| t.name == *name))
            .collect();
        if inputs != INPUT_NAMES {
            return Err(OnnxError::Contract(format!("inputs {inputs:?}, expected {INPUT_NAMES:?}")));
        }
        let outputs: Vec<&str> = graph.output.iter().map(|o| o.name.as_str()).collect();
        if outputs != [OUTPUT_NAME] {
            return Err(OnnxError::Contract(format!("outputs {outputs:?}, expected [{OUTPUT_NAME:?}]")));
        }
        Ok(file)
    }

    /// Reads and parses a file.
    pub fn read(path: &std::path::Path) -> Result<Self, OnnxError> {
        let bytes = std::fs::read(path).map_err(|e| OnnxError::Parse(format!("{}: {e}", path.display())))?;
        Self::parse(&bytes)
    }

    /// A numeric metadata value.
    pub fn number<T: std::str::FromStr>(&self, key: &str) -> Result<T, OnnxError> {
        let raw = self.metadata.get(key).ok_or_else(|| OnnxError::Metadata(format!("{key} is missing")))?;
        raw.trim().parse().map_err(|_| OnnxError::Metadata(format!("{key} = {raw:?} is not a number")))
    }

    /// `(a_min, a_max)` from the metadata.
    pub fn bounds(&self) -> Result<(f32, f32), OnnxError> {
        Ok((self.number("rsu.a_min")?, self.number("rsu.a_max")?))
    }

    /// Copies the actor's parameters out of the initializers, in blob order and layout.
    pub fn weights(&self) -> Result<HostWeights, OnnxError> {
        let graph = self.proto.graph.as_ref().ok_or_else(|| OnnxError::Parse("no graph".into()))?;
        let mut params = Vec::with_capacity(PARAM_COUNT);
        for t in TENSORS {
            let init =
                graph.initializer.iter().find(|i| i.name == t.name).ok_or(OnnxError::MissingInitializer(t.name))?;
            let dims: Vec<usize> = init.dims.iter().map(|&d| d.max(0) as usize).collect();
            if dims != t.shape || init.dims.iter().any(|&d| d < 0) {
                return Err(OnnxError::Shape { name: t.name, expected: t.shape.to_vec(), found: init.dims.clone() });
            }
            let values = float_values(init).ok_or(OnnxError::Data(t.name))?;
            if values.len() != t.len() {
                return Err(OnnxError::Data(t.name));
            }
            match t.shape {
                [out, inp] => push_column_major(&mut params, &values, *out, *inp),
                [stack, out, inp] => {
                    for r in 0..*stack {
                        push_column_major(&mut params, &values[r * out * inp..(r + 1) * out * inp], *out, *inp);
                    }
                }
                _ => params.extend_from_slice(&values),
            }
        }
        let (a_min, a_max) = self.bounds()?;
        ActorWeights::from_params(a_min, a_max, params).map_err(OnnxError::Weights)
    }
}

/// Torch's row-major `[out, in]` into nalgebra's column-major `out × in`.
fn push_column_major(params: &mut Vec<f32>, row_major: &[f32], out: usize, inp: usize) {
    for c in 0..inp {
        for r in 0..out {
            params.push(row_major[r * inp + c]);
        }
    }
}

fn float_values(t: &TensorProto) -> Option<Vec<f32>> {
    const FLOAT: i32 = 1;
    if t.data_type != FLOAT {
        return None;
    }
    if !t.float_data.is_empty() {
        return Some(t.float_data.clone());
    }
    if !t.raw_data.len().is_multiple_of(4) {
        return None;
    }
    Some(t.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

/// Writes `bytes` to `path` atomically (temporary file in the same folder, then rename).
pub fn write_atomically(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
