//! What the receiving end of `opr bench cluster` measures, shared by its raw zenoh receiver and
//! its chunk sink (which needs no zenoh).

use std::time::{Duration, Instant};

/// What a receiving end of a benchmark measured: messages and bytes after the first one, over the
/// time from the first to the last (connection setup and warm-up excluded).
#[derive(Clone, Copy, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Received {
    pub messages: u64,
    pub bytes: u64,
    pub seconds: f64,
}

impl Received {
    /// Counts messages until `count` have arrived after the first; `next` yields each one's size
    /// (None: nothing yet). Gives up after `timeout` without a message.
    pub fn measure(count: u64, timeout: Duration, mut next: impl FnMut() -> Result<Option<usize>, String>) -> Result<Self, String> {
        let mut first: Option<Instant> = None;
        let mut r = Received::default();
        let mut last_seen = Instant::now();
        while r.messages < count {
            match next()? {
                Some(len) => {
                    last_seen = Instant::now();
                    if first.is_none() {
                        first = Some(last_seen);
                    } else {
                        r.messages += 1;
                        r.bytes += len as u64;
                    }
                }
                None if last_seen.elapsed() > timeout => return Err(format!("no message for {timeout:?} ({} of {count} received)", r.messages)),
                None => {}
            }
        }
        r.seconds = first.map_or(0.0, |t| t.elapsed().as_secs_f64());
        Ok(r)
    }
}

