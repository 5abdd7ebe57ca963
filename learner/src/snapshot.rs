//! Weight snapshots along each curriculum stage: `snapshots/stage-SS-KK.safetensors` and one line
//! per snapshot in `snapshots/index.jsonl` (what the experiment evaluates).

use crate::error::LearnerError;
use crate::net::Model;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;

/// One line of `snapshots/index.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SnapshotEntry {
    /// Curriculum stage (index into the target order) and its target.
    pub stage: usize,
    pub target: u32,
    /// 1..=snapshots_per_target within the stage; the last is the end of the stage.
    pub point: u32,
    pub env_steps: u64,
    pub stage_steps: u64,
    pub file: String,
}

impl SnapshotEntry {
    pub fn file_name(stage: usize, point: u32) -> String {
        format!("stage-{stage:02}-{point:02}.safetensors")
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |err| LearnerError::Io { path: path.to_path_buf(), err }
}

/// Writes the weights of `model` as `entry.file` and appends `entry` to the index.
pub fn save_snapshot(run_dir: &Path, model: &Model, entry: &SnapshotEntry) -> Result<(), LearnerError> {
    let dir = run_dir.join("snapshots");
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let path = dir.join(&entry.file);
    let flat = model.flat_params()?;
    let n = flat.len();
    let t = candle_core::Tensor::from_vec(flat, n, &model.device)?;
    let map: std::collections::HashMap<String, candle_core::Tensor> = [("flat".to_string(), t)].into();
    candle_core::safetensors::save(&map, &path)?;
    let index = dir.join("index.jsonl");
    let line = serde_json::to_string(entry).map_err(|e| LearnerError::Io { path: index.clone(), err: e.into() })?;
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&index).map_err(io(&index))?;
    writeln!(f, "{line}").map_err(io(&index))?;
    Ok(())
}

/// Loads a snapshot's weights into `model`.
pub fn load_snapshot(path: &Path, model: &Model) -> Result<(), LearnerError> {
    let map = candle_core::safetensors::load(path, &model.device)?;
    let flat = map.get("flat").ok_or_else(|| LearnerError::Snapshot(format!("{}: no tensor `flat` (not a learner snapshot)", path.display())))?;
    model.load_flat(&flat.to_vec1::<f32>()?)?;
    Ok(())
}
