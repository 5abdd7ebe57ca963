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

/// Held until dropped (or the process dies).
#[derive(Debug)]
pub struct RunLock {
    _file: File,
    pub path: PathBuf,
    /// Remove the file when released (host-wide locks in /dev/shm: nothing left behind).
    remove: bool,
}

impl RunLock {
    /// Takes the lock at `path` (created owner-only, parents too) without waiting; the file stays
    /// when released. `what` names the holder in the message another process gets, e.g.
    /// "run X (opr up)".
    pub fn acquire(path: &Path, what: &str) -> Result<Self, LockError> {
        Self::take(path, what, false)
    }

    /// The same, and the file is removed when released. Safe against the unlink race: a lock taken
    /// on a file that was unlinked meanwhile is dropped and taken again on the current file.
    pub fn acquire_removable(path: &Path, what: &str) -> Result<Self, LockError> {
        Self::take(path, what, true)
    }

    fn take(path: &Path, what: &str, remove: bool) -> Result<Self, LockError> {
        use std::os::unix::fs::MetadataExt;
        let io = |err| LockError::Io { path: path.to_path_buf(), err };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        loop {
            let mut file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).mode(0o600).custom_flags(libc::O_NOFOLLOW).open(path).map_err(io)?;
            let meta = file.metadata().map_err(io)?;
            // SAFETY: geteuid has no preconditions.
            if meta.uid() != unsafe { libc::geteuid() } || !meta.file_type().is_file() {
                return Err(io(std::io::Error::other(format!("the lock file belongs to uid {} or is not a regular file; remove it", meta.uid()))));
            }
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
            // The holder before us may have removed the file after we opened it: then ours is a
            // lock on nothing, and the path may already name a newer file.
            let current = std::fs::symlink_metadata(path).ok();
            if current.is_none_or(|c| (c.dev(), c.ino()) != (meta.dev(), meta.ino())) {
                continue;
            }
            let since = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
            file.set_len(0).and_then(|_| file.rewind()).and_then(|_| write!(file, "pid {}, since unix time {since}", std::process::id())).map_err(io)?;
            return Ok(Self { _file: file, path: path.to_path_buf(), remove });
        }
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Unlinked while still held, so nobody can lock this inode after us and believe it current.
        if self.remove {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// The host-wide lock of run `run_id`'s `role` ("run" for the supervisor), in /dev/shm where every
/// process of the host meets (and where a private /dev/shm makes a simulated host).
pub fn host_lock(run_id: &str, role: &str) -> Result<RunLock, LockError> {
    let path = PathBuf::from(format!("/dev/shm/opr-lock-{run_id}-{role}"));
    let what = if role == "run" { format!("run {run_id:?} (opr up)") } else { format!("the {role} of run {run_id:?}") };
    RunLock::acquire_removable(&path, &what)
}

/// Whether another process holds a host-wide lock of run `run_id` (its `opr up`, or a role process
/// started by hand): the run is starting or live even before any of its iceoryx2 nodes exists, so
/// its shared memory must not be taken for leftovers. Locks this process holds do not count.
pub fn run_is_claimed(run_id: &str) -> bool {
    let prefix = format!("opr-lock-{run_id}-");
    let Ok(entries) = std::fs::read_dir("/dev/shm") else { return false };
    entries.flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&prefix)).any(|e| held_by_another(&e.path()))
}

fn held_by_another(path: &Path) -> bool {
    let Ok(mut file) = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NOFOLLOW).open(path) else { return false };
    // SAFETY: flock on a descriptor this function owns; a shared lock taken here is released when
    // the file closes.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) } == 0 {
        return false;
    }
    let mut holder = String::new();
    let _ = file.read_to_string(&mut holder);
    let pid = holder.strip_prefix("pid ").and_then(|r| r.split(',').next()).and_then(|p| p.trim().parse::<u32>().ok());
    pid != Some(std::process::id())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A child forked by one test holds, until it execs, the lock descriptors another test has
    /// open: these tests take turns.
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_and_gets_it_once_released() {
        let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
        let dir = std::env::temp_dir().join(format!("opr-lock-test-{}", std::process::id()));
        let path = dir.join("locks/run.lock");
        let first = RunLock::acquire(&path, "run t").unwrap();
        let e = RunLock::acquire(&path, "run t").unwrap_err().to_string();
        assert!(e.contains("run t is already live") && e.contains(&format!("pid {}", std::process::id())), "{e}");
        drop(first);
        RunLock::acquire(&path, "run t").unwrap();
        // A removable lock leaves nothing, and the next holder gets a fresh file.
        let gone = dir.join("gone.lock");
        let held = RunLock::acquire_removable(&gone, "x").unwrap();
        assert!(RunLock::acquire_removable(&gone, "x").is_err());
        drop(held);
        assert!(!gone.exists());
        RunLock::acquire_removable(&gone, "x").unwrap();
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn a_run_is_claimed_while_another_process_holds_one_of_its_locks_and_not_by_our_own() {
        let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
        let id = format!("claimtest{}", std::process::id());
        assert!(!run_is_claimed(&id));
        let own = host_lock(&id, "run").unwrap();
        assert!(!run_is_claimed(&id), "this process's own lock does not count");
        drop(own);
        // Another process (util-linux `flock`) holds the replay server's lock of the run.
        let path = format!("/dev/shm/opr-lock-{id}-replay");
        let mut other = std::process::Command::new("flock").args(["-o", "-x", &path, "sleep", "20"]).spawn().expect("the flock command (util-linux)");
        let t0 = std::time::Instant::now();
        while !run_is_claimed(&id) {
            assert!(t0.elapsed() < std::time::Duration::from_secs(5), "the other process's lock was not seen");
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let _ = other.kill();
        let _ = other.wait();
        assert!(!run_is_claimed(&id), "released when its holder died");
        let _ = std::fs::remove_file(&path);
    }
}
