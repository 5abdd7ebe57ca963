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

/// Writes the weights of `model` as `entry.file` (whole or not at all) and then appends `entry`
/// to the index, synced: an index line always names a complete file. A line torn by a kill is
/// ended before the next is appended; a point written again after a resume appends its line
/// again ([`read_index`] keeps the last).
pub fn save_snapshot(run_dir: &Path, model: &Model, entry: &SnapshotEntry) -> Result<(), LearnerError> {
    let dir = run_dir.join("snapshots");
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let flat = model.flat_params()?;
    let n = flat.len();
    let t = candle_core::Tensor::from_vec(flat, n, &model.device)?;
    let map: std::collections::HashMap<String, candle_core::Tensor> = [("flat".to_string(), t)].into();
    crate::checkpoint::save_tensors_durably(&map, &dir.join(&entry.file))?;
    let index = dir.join("index.jsonl");
    let mut line = serde_json::to_string(entry).map_err(|e| LearnerError::Io { path: index.clone(), err: e.into() })?;
    line.push('\n');
    let torn = std::fs::read(&index).is_ok_and(|b| b.last().is_some_and(|&c| c != b'\n'));
    if torn {
        line.insert(0, '\n');
    }
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&index).map_err(io(&index))?;
    f.write_all(line.as_bytes()).and_then(|()| f.sync_data()).map_err(io(&index))?;
    Ok(())
}

/// The snapshots `snapshots/index.jsonl` names, one per (stage, point), the last line written
/// for each (a point written again after a resume), in stage and point order, and the lines that
/// do not parse (writes torn by a kill: every line is written whole and synced), skipped.
pub fn read_index(run_dir: &Path) -> Result<(Vec<SnapshotEntry>, Vec<String>), LearnerError> {
    let path = run_dir.join("snapshots/index.jsonl");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let mut by_point = std::collections::BTreeMap::new();
    let mut torn = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        match serde_json::from_str::<SnapshotEntry>(line) {
            Ok(e) => {
                by_point.insert((e.stage, e.point), e);
            }
            Err(_) => torn.push(line.to_string()),
        }
    }
    Ok((by_point.into_values().collect(), torn))
}

/// Loads a snapshot's weights into `model`.
pub fn load_snapshot(path: &Path, model: &Model) -> Result<(), LearnerError> {
    let map = candle_core::safetensors::load(path, &model.device)?;
    let flat = map.get("flat").ok_or_else(|| LearnerError::Snapshot(format!("{}: no tensor `flat` (not a learner snapshot)", path.display())))?;
    model.load_flat(&flat.to_vec1::<f32>()?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use opr_policy::net::NetConfig;

    fn entry(stage: usize, point: u32, env_steps: u64) -> SnapshotEntry {
        SnapshotEntry { stage, target: 0, point, env_steps, stage_steps: 0, file: SnapshotEntry::file_name(stage, point) }
    }

    /// A kill tore the index's last line, and the resumed run wrote point (0, 2) again: the torn
    /// line is ended before the next, skipped and reported, and each point is read once, its
    /// last line winning; every named file is whole.
    #[test]
    fn an_index_torn_by_a_kill_and_a_point_written_again_read_back_once_each() {
        let dir = tempfile::tempdir().unwrap();
        let model = Model::new(NetConfig::mlp(2, 2, 2, 4), 1).unwrap();
        save_snapshot(dir.path(), &model, &entry(0, 1, 10)).unwrap();
        save_snapshot(dir.path(), &model, &entry(0, 2, 20)).unwrap();
        let index = dir.path().join("snapshots/index.jsonl");
        let mut f = std::fs::OpenOptions::new().append(true).open(&index).unwrap();
        f.write_all(br#"{"stage":1,"target":0,"po"#).unwrap();
        drop(f);
        save_snapshot(dir.path(), &model, &entry(0, 2, 21)).unwrap();
        save_snapshot(dir.path(), &model, &entry(1, 1, 30)).unwrap();
        let (snaps, torn) = read_index(dir.path()).unwrap();
        assert_eq!(snaps, [entry(0, 1, 10), entry(0, 2, 21), entry(1, 1, 30)]);
        assert_eq!(torn, [r#"{"stage":1,"target":0,"po"#]);
        for s in &snaps {
            load_snapshot(&dir.path().join("snapshots").join(&s.file), &model).unwrap();
        }
        assert!(!dir.path().join("snapshots/stage-00-02.tmp").exists(), "a temporary file was left");
    }
}
