//! What the process tests (`e2e.rs`, `cluster.rs`) share.

use std::process::Child;

/// A child process killed when dropped, so a test that fails leaves no process holding its run id
/// for the tests after it.
pub struct Running(pub Option<Child>);

impl Running {
    pub fn id(&self) -> u32 {
        self.0.as_ref().map(Child::id).unwrap_or(0)
    }
    /// The child, no longer killed on drop (to wait for it).
    pub fn take(mut self) -> Child {
        self.0.take().expect("running")
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
