//! The same ONNX file through tract-onnx (pinned `=0.23.10`), as a [`Policy`] on std hosts.
//!
//! Every input is pinned to its contract shape before `into_optimized` (tract's optimiser fails or slows
//! down on symbolic dimensions), and one `SimpleState` is reused across calls.

use std::sync::Arc;

use tract_onnx::prelude::*;

use crate::graph::{Graph, N_MAX};
use crate::model::Policy;
use crate::onnx::{OnnxError, OnnxFile};
use crate::tensor::DenseInputs;

type Plan = TypedSimplePlan;

/// The ONNX actor run by tract.
pub struct TractPolicy {
    plan: Arc<Plan>,
    state: TypedSimpleState,
    dense: Box<DenseInputs<N_MAX>>,
    bounds: (f32, f32),
}

impl TractPolicy {
    /// Loads, checks against the contract, pins shapes and optimises.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, OnnxError> {
        let file = OnnxFile::parse(bytes)?;
        let bounds = file.bounds()?;
        let tract = |e: TractError| OnnxError::Parse(format!("{e:#}"));
        let mut model = tract_onnx::onnx().model_for_proto_model(&file.proto).map_err(tract)?;
        let dense = DenseInputs::<N_MAX>::new();
        let mut shapes: Vec<Vec<usize>> = Vec::new();
        dense.for_each_input(|_, shape, _| shapes.push(shape.to_vec()));
        for (index, shape) in shapes.iter().enumerate() {
            model = model.with_input_fact(index, f32::fact(shape).into()).map_err(tract)?;
        }
        let plan = model.into_optimized().map_err(tract)?.into_runnable().map_err(tract)?;
        let state = plan.spawn().map_err(tract)?;
        Ok(Self { plan, state, dense: Box::new(dense), bounds })
    }

    /// Loads from a file.
    pub fn from_path(path: &std::path::Path) -> Result<Self, OnnxError> {
        let bytes = std::fs::read(path).map_err(|e| OnnxError::Parse(format!("{}: {e}", path.display())))?;
        Self::from_bytes(&bytes)
    }

    /// Number of nodes in the optimised plan.
    pub fn plan_nodes(&self) -> usize {
        self.plan.model().nodes().len()
    }

    /// Runs the dense inputs as they are (for golden tests on recorded tensors).
    pub fn run_dense(&mut self, dense: &DenseInputs<N_MAX>) -> TractResult<[f32; N_MAX]> {
        let mut inputs: TVec<TValue> = tvec![];
        let mut error = None;
        dense.for_each_input(|_, shape, values| {
            let data: Vec<f32> = values.collect();
            match Tensor::from_shape(shape, &data) {
                Ok(t) => inputs.push(t.into()),
                Err(e) => error = Some(e),
            }
        });
        if let Some(e) = error {
            return Err(e);
        }
        let outputs = self.state.run(inputs)?;
        let view = outputs[0].try_as_plain_ram()?;
        let slice = view.as_slice::<f32>()?;
        let mut out = [0.0; N_MAX];
        if slice.len() != N_MAX {
            return Err(TractError::msg(format!("output has {} values, expected {N_MAX}", slice.len())));
        }
        out.copy_from_slice(slice);
        Ok(out)
    }
}

impl<const E: usize> Policy<N_MAX, E> for TractPolicy {
    type Error = TractError;

    fn infer(&mut self, graph: &Graph<N_MAX, E>, out: &mut [f32; N_MAX]) -> Result<(), Self::Error> {
        let mut dense = std::mem::take(&mut self.dense);
        dense.fill(graph);
        let result = self.run_dense(&dense);
        self.dense = dense;
        *out = result?;
        Ok(())
    }

    fn bounds(&self) -> (f32, f32) {
        self.bounds
    }
}
