//! A segment that cannot be written leaves nothing behind and reports the I/O error itself.
//! The failure is real: the test reruns itself in a child process whose file-size limit is 0
//! (`ulimit -f 0`, SIGXFSZ ignored), so every write to a file fails with EFBIG.

use opr_replay::persist::{segments, EpisodeLog};
use std::path::Path;
use std::process::Command;

const CHILD_DIR: &str = "OPR_WRITE_FAILURE_DIR";

fn in_child(dir: &Path) {
    let err = match EpisodeLog::create(dir) {
        Ok(_) => panic!("writing past a file-size limit of 0 succeeded"),
        Err(e) => e,
    };
    let text = err.to_string();
    assert!(text.contains("File too large"), "{text}");
    assert!(!text.contains("I/O error from writing"), "the io error is wrapped: {text}");
    assert!(segments(dir).is_empty(), "the segment that failed was left behind: {:?}", segments(dir));
}

#[test]
fn a_segment_that_fails_to_start_is_removed_and_its_error_is_the_io_error() {
    if let Some(dir) = std::env::var_os(CHILD_DIR) {
        return in_child(Path::new(&dir));
    }
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new("sh")
        .args(["-c", r#"ulimit -f 0 && trap '' XFSZ && exec "$0" "$@""#])
        .arg(std::env::current_exe().unwrap())
        .args(["--exact", "a_segment_that_fails_to_start_is_removed_and_its_error_is_the_io_error", "--test-threads=1"])
        .env(CHILD_DIR, dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout.contains("1 passed"), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(segments(dir.path()).is_empty());
}
