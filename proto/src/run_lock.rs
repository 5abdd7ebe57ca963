//! A process's claim on a run: an exclusive `flock` on a file in the run folder, held for the
//! process's life. The kernel drops it when the holder dies (SIGKILL included), so a dead run's
//! lock never blocks a restart, while a live one refuses a second `opr up` of the same run or a
//! second replay server writing the same episode log.

use std::fs::File;
use std::io::{Read, Seek, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{what} is already live ({holder}; lock {path}): stop it first, or use another run id and run folder")]
    Held { what: String, holder: String, path: PathBuf },
    #[error("cannot lock {path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
}

/// Held until dropped (or the process dies). The file stays; only the lock matters.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
    pub path: PathBuf,
}

impl RunLock {
    /// Takes the lock at `path` (created owner-only, parents too) without waiting. `what` names the
    /// holder in the message another process gets, e.g. "run X (opr up)".
    pub fn acquire(path: &Path, what: &str) -> Result<Self, LockError> {
        let io = |err| LockError::Io { path: path.to_path_buf(), err };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).mode(0o600).custom_flags(libc::O_NOFOLLOW).open(path).map_err(io)?;
        // SAFETY: flock on a descriptor this function owns.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() != Some(libc::EWOULDBLOCK) {
                return Err(io(err));
            }
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = if holder.trim().is_empty() { "holder unknown".to_string() } else { holder.trim().to_string() };
            return Err(LockError::Held { what: what.to_string(), holder, path: path.to_path_buf() });
        }
        let since = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        file.set_len(0).and_then(|_| file.rewind()).and_then(|_| write!(file, "pid {}, since unix time {since}", std::process::id())).map_err(io)?;
        Ok(Self { _file: file, path: path.to_path_buf() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_and_gets_it_once_released() {
        let dir = std::env::temp_dir().join(format!("opr-lock-test-{}", std::process::id()));
        let path = dir.join("locks/run.lock");
        let first = RunLock::acquire(&path, "run t").unwrap();
        let e = RunLock::acquire(&path, "run t").unwrap_err().to_string();
        assert!(e.contains("run t is already live") && e.contains(&format!("pid {}", std::process::id())), "{e}");
        drop(first);
        RunLock::acquire(&path, "run t").unwrap();
        let _ = std::fs::remove_dir_all(dir);
    }
}
