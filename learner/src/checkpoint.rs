//! Learner checkpoints: every piece of learner state that influences future updates or reported
//! counters, written atomically.
//!
//! Layout in the run folder: `ckpt-<updates>.safetensors` and `checkpoint.json`, which names the
//! tensor file and holds the rest ([`CheckpointMeta`]). Tensors:
//!
//! * `w.<var>`, `m.<var>`, `v.<var>` — weights and Adam's moments (its step count is `adam_t`);
//! * `avg.<var>` — the trust region's average network (`average: true`);
//! * `ewc.<k>.fisher.<var>`, `ewc.<k>.theta.<var>` — EWC anchor k < `ewc_anchors`.
//!
//! The learner's random state is not a tensor: each update's generator is derived from the run seed
//! and the update counter (see [`crate::learner`]). Each file is written to a temporary name,
//! fsynced and renamed; `checkpoint.json` is renamed last, so it always names a complete tensor
//! file — a crash at any moment leaves the previous checkpoint intact.

use crate::a2c::Adam;
use crate::learner::Progress;
use crate::metrics::EpisodeTracker;
use crate::net::{Model, NetConfig};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// The tensor file, relative to the run folder.
    pub tensors: String,
    /// Counters and the curriculum position (stored flat: `policy_version`, `updates`, `stage`, …).
    #[serde(flatten)]
    pub progress: Progress,
    /// Episodes finished over the whole run.
    pub episodes: u64,
    pub adam_t: u64,
    /// The target being trained (`order[stage]`).
    pub target: u32,
    /// The network's architecture hash (a checkpoint of another architecture is refused).
    pub arch_hash: u32,
    pub wall_s: f64,
    /// The tensor file holds the trust region's average network.
    #[serde(default)]
    pub average: bool,
    /// EWC anchors in the tensor file.
    #[serde(default)]
    pub ewc_anchors: usize,
    /// The episode window of the solve condition and the episodes in progress (None: written by
    /// an older learner).
    #[serde(default)]
    pub tracker: Option<EpisodeTracker>,
    /// `learner.algorithm` of the learner that wrote it (empty: an older learner, ACER's state).
    #[serde(default)]
    pub algorithm: String,
    /// The on-policy update's entropy-floor weight λ (`learner.a2c.entropy_floor`; 0: none, or an
    /// older learner).
    #[serde(default)]
    pub entropy_extra: f32,
    /// The on-policy update's action-floor weight λ (`learner.a2c.action_floor`; 0: none, or an
    /// older learner).
    #[serde(default)]
    pub action_floor_extra: f32,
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

impl CheckpointError {
    /// The operating system's error underneath, if any.
    pub fn io_error(&self) -> Option<&std::io::Error> {
        match self {
            Self::Io { err, .. } => Some(err),
            Self::Tensors { err, .. } => crate::error::candle_io(err),
            _ => None,
        }
    }
}

/// The tensors of a loaded checkpoint.
pub struct CheckpointTensors {
    pub path: PathBuf,
    map: HashMap<String, Tensor>,
}

impl CheckpointTensors {
    pub fn contains(&self, key: &str) -> bool {
        self.map.contains_key(key)
    }

    /// The tensor `key`, which must have the shape `dims`.
    pub fn get(&self, key: &str, dims: &[usize]) -> Result<Tensor, CheckpointError> {
        let t = self.map.get(key).ok_or_else(|| self.mismatch(format!("no tensor `{key}`")))?;
        if t.dims() != dims {
            return Err(self.mismatch(format!("`{key}`: shape {:?}, expected {dims:?}", t.dims())));
        }
        Ok(t.clone())
    }

    pub fn mismatch(&self, what: String) -> CheckpointError {
        CheckpointError::Mismatch { path: self.path.clone(), what }
    }
}

fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Writes `tensors` to `path` whole or not at all: a temporary file, synced, renamed into place,
/// and the rename made durable (a kill or a full disk leaves the old file or none, never half).
pub fn save_tensors_durably(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<(), CheckpointError> {
    let tmp = path.with_extension("tmp");
    candle_core::safetensors::save(tensors, &tmp).map_err(|err| CheckpointError::Tensors { path: tmp.clone(), err })?;
    let io = |err| CheckpointError::Io { path: path.to_path_buf(), err };
    std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)?;
    if let Some(dir) = path.parent() {
        sync_dir(dir);
    }
    Ok(())
}

/// Writes `bytes` to `path` whole or not at all (a synced temporary file renamed into place; the
/// rename made durable): a kill or a full disk leaves the old file or none, never a torn one.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(bytes)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)?;
    if let Some(dir) = path.parent() {
        sync_dir(dir);
    }
    Ok(())
}

/// Weights and Adam's moments as named tensors (`w.`, `m.`, `v.` + variable name).
pub fn adam_tensors(adam: &Adam) -> HashMap<String, Tensor> {
    let mut tensors = HashMap::new();
    for (name, var, m, v) in &adam.state {
        tensors.insert(format!("w.{name}"), var.as_tensor().clone());
        for (prefix, moment) in [("m", m), ("v", v)] {
            let t = Tensor::from_slice(moment, var.shape(), var.device()).expect("a moment has its variable's size");
            tensors.insert(format!("{prefix}.{name}"), t);
        }
    }
    tensors
}

/// Saves `tensors` and `meta` into `run_dir` and removes older tensor files.
pub fn save(run_dir: &Path, tensors: &HashMap<String, Tensor>, mut meta: CheckpointMeta) -> Result<(), CheckpointError> {
    meta.tensors = format!("ckpt-{:010}.safetensors", meta.progress.updates);
    // The tensor file's name must be durable before a checkpoint.json that names it.
    save_tensors_durably(tensors, &run_dir.join(&meta.tensors))?;
    let json_path = run_dir.join("checkpoint.json");
    let json = serde_json::to_vec_pretty(&meta).map_err(|err| CheckpointError::Json { path: json_path.clone(), err })?;
    write_atomically(&json_path, &json).map_err(|err| CheckpointError::Io { path: json_path.clone(), err })?;
    for e in std::fs::read_dir(run_dir).map_err(|err| CheckpointError::Io { path: run_dir.into(), err })?.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with("ckpt-") && name != meta.tensors {
            let _ = std::fs::remove_file(e.path());
        }
    }
    Ok(())
}

/// Reads `run_dir/checkpoint.json` (None when there is none) and its tensor file, refusing a
/// checkpoint of another architecture than `net`.
pub fn read(run_dir: &Path, net: &NetConfig, device: &Device) -> Result<Option<(CheckpointMeta, CheckpointTensors)>, CheckpointError> {
    let json_path = run_dir.join("checkpoint.json");
    let text = match std::fs::read(&json_path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(err) => return Err(CheckpointError::Io { path: json_path, err }),
    };
    let meta: CheckpointMeta = serde_json::from_slice(&text).map_err(|err| CheckpointError::Json { path: json_path.clone(), err })?;
    if meta.arch_hash != net.arch_hash() {
        return Err(CheckpointError::Mismatch { path: json_path, what: format!("architecture {:#x}, this learner builds {:#x}", meta.arch_hash, net.arch_hash()) });
    }
    let path = run_dir.join(&meta.tensors);
    let map = candle_core::safetensors::load(&path, device).map_err(|err| CheckpointError::Tensors { path: path.clone(), err })?;
    Ok(Some((meta, CheckpointTensors { path, map })))
}

/// Sets the weights and Adam's moments and step from `tensors`.
pub fn restore_adam(tensors: &CheckpointTensors, adam: &mut Adam, adam_t: u64) -> Result<(), CheckpointError> {
    for (name, var, m, v) in &mut adam.state {
        let dims = var.dims().to_vec();
        let w = tensors.get(&format!("w.{name}"), &dims)?;
        var.set(&w).map_err(|err| CheckpointError::Tensors { path: tensors.path.clone(), err })?;
        for (prefix, moment) in [("m", &mut *m), ("v", &mut *v)] {
            let t = tensors.get(&format!("{prefix}.{name}"), &dims)?;
            *moment = t.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(|err| CheckpointError::Tensors { path: tensors.path.clone(), err })?;
        }
    }
    adam.t = adam_t;
    Ok(())
}

/// Loads only the weights of `run_dir`'s checkpoint into `model` (to evaluate a run's final
/// policy); None when there is none.
pub fn load_weights(run_dir: &Path, model: &Model) -> Result<Option<CheckpointMeta>, CheckpointError> {
    let Some((meta, tensors)) = read(run_dir, &model.net.config, &model.device)? else { return Ok(None) };
    for (name, var) in model.sorted_vars() {
        let w = tensors.get(&format!("w.{name}"), var.dims())?;
        var.set(&w).map_err(|err| CheckpointError::Tensors { path: tensors.path.clone(), err })?;
    }
    Ok(Some(meta))
}

/// Loads the weights and Adam's state of `run_dir`'s checkpoint into `model` and `adam` (None when
/// there is none). The rest of the learner's state: [`crate::learner::Learner::load_checkpoint`].
pub fn load(run_dir: &Path, model: &Model, adam: &mut Adam) -> Result<Option<CheckpointMeta>, CheckpointError> {
    let Some((meta, tensors)) = read(run_dir, &model.net.config, &model.device)? else { return Ok(None) };
    restore_adam(&tensors, adam, meta.adam_t)?;
    Ok(Some(meta))
}
