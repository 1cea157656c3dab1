//! The Burn records of an agent's checkpoint files: Burn modules and Adam records in Burn's named MessagePack format at full
//! precision, one file per part, with errors that name the file. Agents call these from `Agent::save` and
//! their `load` functions, into and from the folder they are given.

use std::path::Path;

use burn::module::{AutodiffModule, Module};
use burn::optim::Optimizer;
use burn::optim::adaptor::OptimizerAdaptor;
use burn::prelude::Backend;
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder, Recorder, RecorderError};
use burn::tensor::backend::AutodiffBackend;

use super::AgentError;

fn recorder() -> NamedMpkFileRecorder<FullPrecisionSettings> {
    NamedMpkFileRecorder::new()
}

fn write_error(dir: &Path, e: RecorderError) -> AgentError {
    AgentError::file(dir, format!("cannot write weights: {e}"))
}

fn read_error(dir: &Path, name: &str, e: RecorderError) -> AgentError {
    AgentError::file(
        &dir.join(format!("{name}.mpk")),
        format!("cannot load ({e}): the checkpoint is corrupt or of another architecture"),
    )
}

/// `dir/name.mpk` from a module.
pub fn save_module<B: Backend, M: Module<B>>(
    m: &M,
    dir: &Path,
    name: &str,
) -> Result<(), AgentError> {
    m.clone()
        .save_file(dir.join(name), &recorder())
        .map_err(|e| write_error(dir, e))
}

/// A module of `fresh`'s architecture with the weights of `dir/name.mpk`.
pub fn load_module<B: Backend, M: Module<B>>(
    fresh: M,
    dir: &Path,
    name: &str,
    device: &B::Device,
) -> Result<M, AgentError> {
    fresh
        .load_file(dir.join(name), &recorder(), device)
        .map_err(|e| read_error(dir, name, e))
}

type AdamOf<M, B> = OptimizerAdaptor<burn::optim::Adam, M, B>;

/// `dir/name.mpk` from an Adam optimiser's state.
pub fn save_optim<B: AutodiffBackend, M: AutodiffModule<B>>(
    optim: &AdamOf<M, B>,
    dir: &Path,
    name: &str,
) -> Result<(), AgentError> {
    Recorder::<B>::record(&recorder(), optim.to_record(), dir.join(name))
        .map_err(|e| write_error(dir, e))
}

/// `optim` with the state of `dir/name.mpk`.
pub fn load_optim<B: AutodiffBackend, M: AutodiffModule<B>>(
    optim: AdamOf<M, B>,
    dir: &Path,
    name: &str,
    device: &B::Device,
) -> Result<AdamOf<M, B>, AgentError> {
    let record = Recorder::<B>::load(&recorder(), dir.join(name), device)
        .map_err(|e| read_error(dir, name, e))?;
    Ok(optim.load_record(record))
}
