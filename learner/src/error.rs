//! The learner's errors, and which of them a restart cannot fix.

use crate::checkpoint::CheckpointError;
use std::io;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Bus(#[from] opr_proto::bus::BusError),
    #[error("network: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: io::Error },
    #[error("iceoryx2 {0}")]
    Send(String),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("snapshot {0}")]
    Snapshot(String),
    /// A loss or the weights turned NaN or infinite: what, at which update, and a hint.
    #[error("{0}")]
    NonFinite(String),
    /// A config value the learner cannot run with (the launcher's validation should have caught it).
    #[error("config: {0}")]
    Config(String),
    /// A core method called in the wrong curriculum phase (a bug of the caller).
    #[error("learner core: {0}")]
    Usage(String),
}

impl LearnerError {
    /// True when restarting the learner would fail the same way: non-finite training, a bad
    /// config, or a disk that is full, over quota or read-only.
    pub fn is_permanent(&self) -> bool {
        match self {
            Self::NonFinite(_) | Self::Config(_) => true,
            Self::Io { err, .. } => storage_exhausted(err),
            Self::Candle(err) => candle_io(err).is_some_and(storage_exhausted),
            // A checkpoint of another network fails the same way on every restart.
            Self::Checkpoint(err) => matches!(err, crate::checkpoint::CheckpointError::Mismatch { .. }) || err.io_error().is_some_and(storage_exhausted),
            _ => false,
        }
    }
}

/// Disk full, quota exceeded or a read-only filesystem.
pub fn storage_exhausted(err: &io::Error) -> bool {
    use io::ErrorKind::{QuotaExceeded, ReadOnlyFilesystem, StorageFull};
    matches!(err.kind(), StorageFull | QuotaExceeded | ReadOnlyFilesystem) || matches!(err.raw_os_error(), Some(libc::ENOSPC | libc::EDQUOT | libc::EROFS))
}

/// The I/O error inside a candle error (safetensors writes report theirs wrapped).
pub(crate) fn candle_io(err: &candle_core::Error) -> Option<&io::Error> {
    use candle_core::Error as E;
    match err {
        E::Io(e) => Some(e),
        E::SafeTensor(e) => std::error::Error::source(e).and_then(|s| s.downcast_ref::<io::Error>()),
        E::WithBacktrace { inner, .. } | E::Context { inner, .. } | E::WithPath { inner, .. } => candle_io(inner),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn os(code: i32) -> io::Error {
        io::Error::from_raw_os_error(code)
    }

    #[test]
    fn full_or_read_only_disks_and_non_finite_training_are_permanent() {
        let path = PathBuf::from("/runs/x/metrics.csv");
        for code in [libc::ENOSPC, libc::EDQUOT, libc::EROFS] {
            assert!(LearnerError::Io { path: path.clone(), err: os(code) }.is_permanent(), "errno {code}");
            assert!(LearnerError::Checkpoint(CheckpointError::Io { path: path.clone(), err: os(code) }).is_permanent(), "errno {code}");
            let wrapped = candle_core::Error::Io(os(code)).with_path(&path);
            assert!(LearnerError::Candle(wrapped).is_permanent(), "errno {code}");
        }
        assert!(LearnerError::Io { path: path.clone(), err: io::Error::from(io::ErrorKind::StorageFull) }.is_permanent());
        assert!(LearnerError::NonFinite("the on-policy loss is NaN at update 3".into()).is_permanent());
        assert!(!LearnerError::Io { path: path.clone(), err: os(libc::ENOENT) }.is_permanent());
        assert!(LearnerError::Checkpoint(CheckpointError::Mismatch { path: path.clone(), what: "architecture 0x1".into() }).is_permanent());
        assert!(!LearnerError::Checkpoint(CheckpointError::Io { path, err: os(libc::EINTR) }).is_permanent());
        assert!(!LearnerError::Snapshot("x".into()).is_permanent());
    }

    #[test]
    fn the_io_error_inside_a_failed_safetensors_write_is_found() {
        let t = candle_core::Tensor::zeros(2, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
        let map: std::collections::HashMap<String, candle_core::Tensor> = [("x".to_string(), t)].into();
        let err = candle_core::safetensors::save(&map, "/nonexistent-opr-dir/x.safetensors").unwrap_err();
        assert_eq!(candle_io(&err).map(io::Error::kind), Some(io::ErrorKind::NotFound), "{err:?}");
        assert!(!LearnerError::Candle(err).is_permanent());
    }
}
