//! Learner checkpoints: weights, Adam's moments and step, counters — written atomically.
//!
//! Layout in the run folder: `ckpt-<updates>.safetensors` (tensors `w.<name>`, `m.<name>`,
//! `v.<name>`) and `checkpoint.json`, which names the tensor file and holds the counters. Each file
//! is written to a temporary name, fsynced and renamed; `checkpoint.json` is renamed last, so it
//! always names a complete tensor file — a crash at any moment leaves the previous checkpoint intact.

use crate::a2c::Adam;
use crate::net::Model;
use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// The tensor file, relative to the run folder.
    pub tensors: String,
    pub policy_version: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
    pub adam_t: u64,
    /// Curriculum position: the target being trained, its stage and the stage's env steps so far.
    pub target: u32,
    #[serde(default)]
    pub stage: usize,
    #[serde(default)]
    pub stage_steps: u64,
    /// The network's architecture hash (a checkpoint of another architecture is refused).
    pub arch_hash: u32,
    pub wall_s: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{path}: {err}")]
    Tensors { path: PathBuf, err: candle_core::Error },
    #[error("{path}: {err}")]
    Json { path: PathBuf, err: serde_json::Error },
    #[error("{path}: {what}")]
    Mismatch { path: PathBuf, what: String },
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = path.with_extension("tmp");
    let io = |err| CheckpointError::Io { path: path.to_path_buf(), err };
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)?;
    if let Some(dir) = path.parent().and_then(|d| std::fs::File::open(d).ok()) {
        let _ = dir.sync_all();
    }
    Ok(())
}

/// Saves a checkpoint into `run_dir` and removes older tensor files.
pub fn save(run_dir: &Path, model: &Model, adam: &Adam, mut meta: CheckpointMeta) -> Result<(), CheckpointError> {
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    for (name, var, m, v) in &adam.state {
        tensors.insert(format!("w.{name}"), var.as_tensor().clone());
        tensors.insert(format!("m.{name}"), m.clone());
        tensors.insert(format!("v.{name}"), v.clone());
    }
    debug_assert_eq!(adam.state.len(), model.sorted_vars().len());
    meta.tensors = format!("ckpt-{:010}.safetensors", meta.updates);
    let tensor_path = run_dir.join(&meta.tensors);
    let tmp = tensor_path.with_extension("tmp");
    candle_core::safetensors::save(&tensors, &tmp).map_err(|err| CheckpointError::Tensors { path: tmp.clone(), err })?;
    let io = |err| CheckpointError::Io { path: tensor_path.clone(), err };
    std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(io)?;
    std::fs::rename(&tmp, &tensor_path).map_err(io)?;
    let json_path = run_dir.join("checkpoint.json");
    write_atomically(&json_path, &serde_json::to_vec_pretty(&meta).expect("meta serialises"))?;
    for e in std::fs::read_dir(run_dir).map_err(|err| CheckpointError::Io { path: run_dir.into(), err })?.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with("ckpt-") && name != meta.tensors {
            let _ = std::fs::remove_file(e.path());
        }
    }
    Ok(())
}

/// Reads `run_dir/checkpoint.json` (None when there is none) and loads it into `model` and `adam`.
pub fn load(run_dir: &Path, model: &Model, adam: &mut Adam) -> Result<Option<CheckpointMeta>, CheckpointError> {
    let json_path = run_dir.join("checkpoint.json");
    let text = match std::fs::read(&json_path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(err) => return Err(CheckpointError::Io { path: json_path, err }),
    };
    let meta: CheckpointMeta = serde_json::from_slice(&text).map_err(|err| CheckpointError::Json { path: json_path.clone(), err })?;
    if meta.arch_hash != model.net.config.arch_hash() {
        return Err(CheckpointError::Mismatch { path: json_path, what: format!("architecture {:#x}, this learner builds {:#x}", meta.arch_hash, model.net.config.arch_hash()) });
    }
    let tensor_path = run_dir.join(&meta.tensors);
    let tensors = candle_core::safetensors::load(&tensor_path, &model.device).map_err(|err| CheckpointError::Tensors { path: tensor_path.clone(), err })?;
    let get = |k: String| tensors.get(&k).cloned().ok_or_else(|| CheckpointError::Mismatch { path: tensor_path.clone(), what: format!("no tensor {k}") });
    for (name, var, m, v) in &mut adam.state {
        let w = get(format!("w.{name}"))?;
        if w.dims() != var.dims() {
            return Err(CheckpointError::Mismatch { path: tensor_path.clone(), what: format!("{name}: shape {:?}, expected {:?}", w.dims(), var.dims()) });
        }
        var.set(&w).map_err(|err| CheckpointError::Tensors { path: tensor_path.clone(), err })?;
        *m = get(format!("m.{name}"))?;
        *v = get(format!("v.{name}"))?;
    }
    adam.t = meta.adam_t;
    Ok(Some(meta))
}
