//! Model loading, written once for every subcommand that runs a policy: the file is read and checked against
//! the tensor contract before any SUMO starts, and either backend comes out as one [`AnyPolicy`].

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rsu_runtime::adversarial::{Adversary, OmegaFlip};
use rsu_runtime::graph::{Graph, N_MAX};
use rsu_runtime::model::{NativeActor, Policy};
use rsu_runtime::onnx::{HostWeights, OnnxError};
use rsu_runtime::tract::TractPolicy;

use super::args::{Backend, ScenarioName};

/// A model file read once for one backend; [`LoadedPolicy::instance`] makes policies from it (one per
/// closed loop: `eval` needs one per job, on the job's own thread).
pub enum LoadedPolicy {
    Native(HostWeights),
    /// tract's plan is built from the file; the one built to validate it is handed out first.
    Tract {
        path: PathBuf,
        first: Mutex<Option<Box<TractPolicy>>>,
    },
}

/// A model file read once: the policy made from it, and what the outputs record of the file.
pub struct Model {
    /// The model's path and the start of its SHA-256: a retrained model at the same path is another model,
    /// and `eval` must not reuse the jobs of the old one.
    pub label: String,
    /// Its `rsu.source` metadata (what it is: `seeded-init`, `train:<scenario>:seed<S>:step<N>`, …); `None`
    /// without the key.
    pub source: Option<String>,
    /// The policy, for the backend asked for.
    pub policy: LoadedPolicy,
}

/// Reads `model` for `backend`, so that a bad file fails before any SUMO starts, with the file's name; says on
/// stderr when the model is untrained or was trained on another scenario than `scenario` (when one runs).
pub fn load_policy(model: &Path, backend: Backend, scenario: Option<ScenarioName>) -> Result<Model, String> {
    use sha2::Digest;
    let named = |e: OnnxError| format!("{}: {e}", model.display());
    let bytes = std::fs::read(model).map_err(|e| format!("{}: {e}", model.display()))?;
    let digest = sha2::Sha256::digest(&bytes);
    let hex: String = digest.iter().take(8).map(|b| format!("{b:02x}")).collect();
    // The contract (parameter and declared input shapes) is checked alike for both backends.
    let file = sim_harness::model_file::check_contract_of(model, &bytes)?;
    if let Some(scenario) = scenario {
        for warning in sim_harness::model_file::provenance_warnings(&file.metadata, scenario.name()) {
            eprintln!("sim-harness: warning: {}: {warning}", model.display());
        }
    }
    let policy = match backend {
        Backend::Native => LoadedPolicy::Native(file.weights().map_err(named)?),
        Backend::Tract => LoadedPolicy::Tract {
            path: model.to_path_buf(),
            first: Mutex::new(Some(Box::new(TractPolicy::from_path(model).map_err(named)?))),
        },
    };
    Ok(Model {
        label: format!("{} (sha256 {hex}…)", model.display()),
        source: file.metadata.get("rsu.source").cloned(),
        policy,
    })
}

impl LoadedPolicy {
    pub fn instance(&self) -> Result<AnyPolicy<'_>, String> {
        Ok(match self {
            LoadedPolicy::Native(weights) => AnyPolicy::Native(Box::new(NativeActor::new(weights.view()))),
            LoadedPolicy::Tract { path, first } => {
                let cached = first.lock().unwrap_or_else(|e| e.into_inner()).take();
                let policy = match cached {
                    Some(policy) => policy,
                    None => Box::new(TractPolicy::from_path(path).map_err(|e| format!("{}: {e}", path.display()))?),
                };
                AnyPolicy::Tract(policy)
            }
        })
    }
}

/// Either backend behind one type, so each command is written once. Boxed: the native actor's activations
/// are large for a thread's stack.
pub enum AnyPolicy<'w> {
    Native(Box<NativeActor<'w, N_MAX>>),
    Tract(Box<TractPolicy>),
    /// `run --adversary hold|brake|throttle|noise`.
    Adversary(Adversary),
    /// `run --adversary omega-flip`.
    Flipped(Box<OmegaFlip<AnyPolicy<'w>>>),
}

impl<const E: usize> Policy<N_MAX, E> for AnyPolicy<'_> {
    type Error = String;

    fn infer(&mut self, graph: &Graph<N_MAX, E>, out: &mut [f32; N_MAX]) -> Result<(), String> {
        match self {
            AnyPolicy::Native(actor) => {
                let Ok(()) = actor.infer(graph, out);
                Ok(())
            }
            AnyPolicy::Tract(policy) => policy.infer(graph, out).map_err(|e| format!("tract: {e:#}")),
            AnyPolicy::Adversary(policy) => {
                let Ok(()) = policy.infer(graph, out);
                Ok(())
            }
            AnyPolicy::Flipped(policy) => policy.infer(graph, out),
        }
    }

    fn bounds(&self) -> (f32, f32) {
        match self {
            AnyPolicy::Native(actor) => Policy::<N_MAX, E>::bounds(&**actor),
            AnyPolicy::Tract(policy) => Policy::<N_MAX, E>::bounds(&**policy),
            AnyPolicy::Adversary(policy) => Policy::<N_MAX, E>::bounds(policy),
            AnyPolicy::Flipped(policy) => Policy::<N_MAX, E>::bounds(&**policy),
        }
    }
}
