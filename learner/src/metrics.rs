//! Training metrics: episode statistics recovered from chunks, and the run folder's `metrics.csv`.

use opr_proto::traj::{starts_a_life, TrajView, FLAG_DONE, FLAG_SUCCESS, FLAG_TRUNCATED};
use std::collections::{HashMap, VecDeque};
use std::io::Write;
use std::path::Path;

/// Follows every agent's episode across its chunks and keeps the last `window` finished episodes.
/// Only an episode seen from its start is counted: one whose start is not known (the first seen
/// of an agent past its first episode, the next after chunks were lost with an episode's end, those
/// in progress when a learner resumed, whose chunks since the checkpoint are gone) is followed to
/// its end but not counted with a return it only partly holds. Checkpointed whole: a resumed run
/// keeps its solve window.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeTracker {
    window: usize,
    /// Per agent: (episode id, return so far, steps so far). Returns in f64: a sum of finite f32
    /// rewards stays finite, so the checkpoint's JSON always holds a number.
    running: HashMap<u32, (u32, f64, u32)>,
    /// Agents whose running episode's start was not seen (not counted when it ends).
    #[serde(default)]
    unknown_start: std::collections::HashSet<u32>,
    /// A resumed learner: an agent first seen now may be in any episode, even its first.
    #[serde(default)]
    resumed: bool,
    /// Since a target switch, at which every actor starts each agent's next episode: an agent
    /// first seen now starts a known one whatever its id.
    #[serde(default)]
    switched: bool,
    /// (return, length, success) of the last `window` finished episodes.
    recent: VecDeque<(f64, u32, bool)>,
    /// Episodes finished over the whole run (not reset with the window).
    pub episodes: u64,
}

impl EpisodeTracker {
    pub fn new(window: usize) -> Self {
        Self { window, running: HashMap::new(), unknown_start: Default::default(), resumed: false, switched: false, recent: VecDeque::new(), episodes: 0 }
    }

    /// The tracker as a resumed learner continues it: the chunks trained on after its checkpoint
    /// are lost, so no episode in progress is known from its start.
    pub fn resumed(mut self) -> Self {
        self.unknown_start.extend(self.running.keys().copied());
        (self.resumed, self.switched) = (true, false);
        self
    }

    /// Forgets the window and the episodes in progress (a new curriculum target), keeping the count.
    pub fn reset_window(&mut self) {
        // The actors drop the episodes in progress and start new ones on the new target (only
        // its chunks are observed from now on).
        self.running.clear();
        self.unknown_start.clear();
        self.recent.clear();
        (self.resumed, self.switched) = (false, true);
    }

    /// The same episodes with another window length (a resumed run's config may change it).
    pub fn with_window(mut self, window: usize) -> Self {
        self.window = window;
        while self.recent.len() > window {
            self.recent.pop_front();
        }
        self
    }

    /// O(chunk steps).
    pub fn observe(&mut self, v: &TrajView) {
        let a_n = v.shape.agents;
        for (a, &agent) in v.agent_ids().iter().enumerate() {
            for t in 0..v.shape.steps {
                let i = t * a_n + a;
                let ep = v.episode_ids()[i];
                let entry = self.running.entry(agent).or_insert_with(|| {
                    // An agent's first chunk of a fresh run starts its first episode.
                    if !self.switched && (!starts_a_life(ep) || self.resumed) {
                        self.unknown_start.insert(agent);
                    }
                    (ep, 0.0, 0)
                });
                if entry.0 != ep {
                    // Another episode than the one expected: the chunk with the end of the one
                    // before (and this one's start) was lost, or an actor began a later life (it
                    // numbers its episodes apart from its earlier lives', so its first is not
                    // joined to the one an earlier life left unfinished).
                    if !starts_a_life(ep) {
                        self.unknown_start.insert(agent);
                    } else {
                        self.unknown_start.remove(&agent);
                    }
                    *entry = (ep, 0.0, 0);
                }
                entry.1 += v.rewards()[i] as f64;
                entry.2 += 1;
                let f = v.flags()[i];
                if f & (FLAG_DONE | FLAG_TRUNCATED) != 0 {
                    if !self.unknown_start.remove(&agent) {
                        self.recent.push_back((entry.1, entry.2, f & FLAG_SUCCESS != 0));
                        if self.recent.len() > self.window {
                            self.recent.pop_front();
                        }
                        self.episodes += 1;
                    }
                    // The next episode has another id and starts with the next step.
                    *entry = (ep.wrapping_add(1), 0.0, 0);
                }
            }
        }
    }

    pub fn full(&self) -> bool {
        self.recent.len() >= self.window
    }

    /// (mean return, mean length, success share) over the window; zeros before the first episode.
    pub fn means(&self) -> (f64, f64, f64) {
        let n = self.recent.len().max(1) as f64;
        let (r, l, s) = self.recent.iter().fold((0.0, 0.0, 0.0), |acc, &(r, l, s)| (acc.0 + r, acc.1 + l as f64, acc.2 + s as u8 as f64));
        (r / n, l / n, s / n)
    }
}

/// One row of `metrics.csv`.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct MetricsRow {
    pub wall_s: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub frames_per_s: f64,
    pub policy_lag: f64,
    /// The last update's losses and diagnostics.
    pub update: crate::a2c::UpdateStats,
    pub episodes: u64,
    pub mean_return: f64,
    pub mean_length: f64,
    pub success: f64,
    pub target: u32,
    /// Curriculum stage, whether it is collecting, off-policy updates so far and the last one's losses.
    pub stage: u32,
    pub collecting: u32,
    pub off_updates: u64,
    pub acer: crate::acer::AcerStats,
}

impl MetricsRow {
    pub const HEADER: &'static str =
        "wall_s,env_steps,updates,frames_per_s,policy_lag,loss,policy_loss,value_loss,entropy,mean_rho,grad_norm,episodes,mean_return,mean_length,success,target,stage,collecting,off_updates,acer_loss,acer_q_loss,acer_kl,acer_rho,entropy_weight,hbsr,least_action_prob,action_floor_weight";

    fn csv(&self) -> String {
        format!(
            "{:.3},{},{},{:.1},{:.3},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{},{:.3},{:.2},{:.3},{},{},{},{},{:.5},{:.5},{:.5},{:.4},{:.4},{:.5},{:.6},{:.4}",
            self.wall_s,
            self.env_steps,
            self.updates,
            self.frames_per_s,
            self.policy_lag,
            self.update.loss,
            self.update.policy_loss,
            self.update.value_loss,
            self.update.entropy,
            self.update.mean_rho,
            self.update.grad_norm,
            self.episodes,
            self.mean_return,
            self.mean_length,
            self.success,
            self.target,
            self.stage,
            self.collecting,
            self.off_updates,
            self.acer.loss,
            self.acer.q_loss,
            self.acer.kl,
            self.acer.mean_rho,
            self.update.entropy_weight,
            self.update.hbsr,
            self.update.least_action_prob,
            self.update.action_floor_weight
        )
    }
}

/// Appends rows to `metrics.csv`; writes the header when the file is new or empty.
pub struct MetricsCsv {
    file: std::io::BufWriter<std::fs::File>,
}

impl MetricsCsv {
    /// Opens `path` for appending. A resume passes the update count its checkpoint holds
    /// (`resumed_at`, 0 when it starts afresh): rows from it on are of the timeline the kill
    /// ended, which the resumed run does again (its first row is at that update), and are cut, so
    /// every row stands for the run as it went on and wall time never goes back. A torn last row
    /// (a kill or a full disk mid-write) is cut too. A file of another header (an older build's
    /// columns) or not text is kept beside as `metrics.<n>.csv`, not appended to.
    pub fn open(path: &Path, resumed_at: Option<u64>) -> std::io::Result<Self> {
        let old = match std::fs::read(path) {
            Ok(bytes) => Some(bytes),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(e),
        };
        if let Some(bytes) = old {
            match kept_rows(&bytes, resumed_at) {
                Some(kept) if kept.len() != bytes.len() => crate::checkpoint::write_atomically(path, kept.as_bytes())?,
                Some(_) => {}
                None => {
                    let aside = (1..).map(|n| path.with_extension(format!("{n}.csv"))).find(|p| !p.exists()).expect("a free name");
                    tracing::warn!("{} has other columns than this build writes (or is not text); kept as {}", path.display(), aside.display());
                    std::fs::rename(path, aside)?;
                }
            }
        }
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
        let empty = file.metadata()?.len() == 0;
        let mut file = std::io::BufWriter::new(file);
        if empty {
            writeln!(file, "{}", MetricsRow::HEADER)?;
            file.flush()?;
        }
        Ok(Self { file })
    }
    pub fn append(&mut self, row: &MetricsRow) -> std::io::Result<()> {
        writeln!(self.file, "{}", row.csv())
    }

    #[cfg(test)]
    fn append_row_text(&mut self, row: &str) {
        writeln!(self.file, "{row}").unwrap();
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// What of an existing `metrics.csv` (`bytes`) stays: the header and whole rows, before update
/// `resumed_at` when given; `None` if its header is not this build's.
fn kept_rows(bytes: &[u8], resumed_at: Option<u64>) -> Option<String> {
    // A torn last row has no line end.
    let whole = std::str::from_utf8(&bytes[..bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1)]).ok()?;
    let mut lines = whole.lines();
    let Some(header) = lines.next() else { return Some(String::new()) };
    if header != MetricsRow::HEADER {
        return None;
    }
    let updates = MetricsRow::HEADER.split(',').position(|c| c == "updates").expect("an updates column");
    let mut kept = format!("{header}\n");
    for line in lines {
        let at: Option<u64> = line.split(',').nth(updates).and_then(|u| u.parse().ok());
        if resumed_at.is_none_or(|r| at.is_some_and(|u| u < r)) {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    Some(kept)
}

#[cfg(test)]
mod tests {
    use super::*;
    use opr_proto::traj::{Expect, ObsDtype, TrajKind, TrajShape, TrajWriter, FIRST_EPISODE_ID};

    /// A resume cuts the rows of the timeline its kill ended and a torn last row; an empty file
    /// (killed before its first row) gets its header; another build's file is kept aside.
    #[test]
    fn metrics_csv_holds_one_timeline_of_whole_rows_after_kills_and_resumes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.csv");
        let row = |updates: u64| {
            let mut cols: Vec<String> = MetricsRow::HEADER.split(',').map(|_| "0".to_string()).collect();
            (cols[1], cols[2]) = ((updates * 640).to_string(), updates.to_string());
            cols.join(",")
        };
        std::fs::write(&path, "").unwrap();
        drop(MetricsCsv::open(&path, None).unwrap());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), format!("{}\n", MetricsRow::HEADER), "an empty file gets its header");
        let mut csv = MetricsCsv::open(&path, None).unwrap();
        for u in [10, 20, 30, 40] {
            csv.append_row_text(&row(u));
        }
        csv.flush().unwrap();
        drop(csv);
        // Killed mid-row, then resumed from the checkpoint at update 25.
        let torn = &row(50)[..7];
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(torn.as_bytes()).unwrap();
        let mut csv = MetricsCsv::open(&path, Some(25)).unwrap();
        csv.append_row_text(&row(30));
        csv.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let updates: Vec<&str> = text.lines().skip(1).map(|l| l.split(',').nth(2).unwrap()).collect();
        assert_eq!(updates, ["10", "20", "30"], "{text}");
        assert!(text.starts_with(MetricsRow::HEADER) && text.ends_with('\n'));
        // Without a resume nothing whole is cut.
        drop(MetricsCsv::open(&path, None).unwrap());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
        // Resumed at update 20: its row comes again from the resumed run.
        drop(MetricsCsv::open(&path, Some(20)).unwrap());
        assert_eq!(std::fs::read_to_string(&path).unwrap().lines().skip(1).map(|l| l.split(',').nth(2).unwrap().to_string()).collect::<Vec<_>>(), ["10"]);
        // Bytes that are not text: kept beside as well.
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(b"\xff\xfe\n").unwrap();
        drop(MetricsCsv::open(&path, None).unwrap());
        assert!(std::fs::read(dir.path().join("metrics.1.csv")).unwrap().ends_with(b"\xff\xfe\n"));
        std::fs::remove_file(dir.path().join("metrics.1.csv")).unwrap();
        // An older build's columns: kept beside, a new file begun.
        std::fs::write(&path, "wall_s,env_steps\n1,2\n").unwrap();
        drop(MetricsCsv::open(&path, Some(0)).unwrap());
        assert_eq!(std::fs::read_to_string(dir.path().join("metrics.1.csv")).unwrap(), "wall_s,env_steps\n1,2\n");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), format!("{}\n", MetricsRow::HEADER));
    }

    /// Chunks of agent 7, five steps each: (episode id, reward, flags) per step.
    fn chunk_of(steps: &[(u32, f32, u8)]) -> opr_proto::AlignedBuf {
        let shape = TrajShape { agents: 1, steps: steps.len(), obs_len: 1, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 };
        let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
        w.set_agent_ids(&[7]);
        for (t, &(ep, r, flags)) in steps.iter().enumerate() {
            w.set_step(t, 0, ep, &[0.0f32], 0, r, flags, &[0.5, 0.5], &[0.0, 0.0]);
        }
        w.set_bootstrap_obs(0, &[0.0f32]);
        buf
    }

    fn five(ep: u32, done_at: Option<usize>) -> Vec<(u32, f32, u8)> {
        (0..5).map(|t| if Some(t) == done_at { (ep, 1.0, FLAG_DONE) } else if done_at.is_some_and(|d| t > d) { (ep + 1, 1.0, 0) } else { (ep, 1.0, 0) }).collect()
    }

    /// An episode is counted only when the tracker saw it from its start: lost chunks (a learner
    /// restarted past them, a link that dropped them) leave it uncounted, not counted short.
    #[test]
    fn episodes_whose_chunks_were_lost_are_not_counted_short() {
        let feed = |t: &mut EpisodeTracker, steps: Vec<(u32, f32, u8)>| t.observe(&TrajView::parse(chunk_of(&steps).as_bytes(), &Expect::any()).unwrap());
        // The first episode whole: counted, 10 steps.
        let mut t = EpisodeTracker::new(10);
        feed(&mut t, five(1, None));
        feed(&mut t, five(1, Some(4)));
        assert_eq!((t.episodes, t.means()), (1, (10.0, 10.0, 0.0)));
        // Losing the chunk that held episode 2's end and 3's start: 3 is not counted from its
        // middle (a chunk lost within one episode the ids cannot show).
        feed(&mut t, five(2, None));
        feed(&mut t, five(3, None));
        feed(&mut t, five(3, Some(2)));
        assert_eq!(t.episodes, 1, "episode 3 was seen from its middle");
        // Episode 4 started within that chunk, seen from its start: counted, 2 + 2 steps.
        feed(&mut t, five(4, Some(1)));
        assert_eq!(t.episodes, 2);
        assert_eq!(t.recent.back(), Some(&(4.0, 4, false)));
        // A resumed tracker counts none of the episodes then in progress.
        let mut r = t.clone().resumed();
        feed(&mut r, five(5, Some(4)));
        assert_eq!(r.episodes, 2, "episode 5 was in progress at the checkpoint");
        feed(&mut r, five(6, Some(4)));
        assert_eq!(r.episodes, 3);
        // A first chunk past an agent's first episode starts no known episode either; the first
        // episode of an actor's life is known again.
        let mut late = EpisodeTracker::new(10);
        feed(&mut late, five(9, Some(4)));
        assert_eq!(late.episodes, 0);
        feed(&mut late, five(FIRST_EPISODE_ID, Some(4)));
        assert_eq!(late.episodes, 1);
        // After a target switch the actors start new episodes: an agent first seen then starts one.
        late.reset_window();
        feed(&mut late, five(12, Some(4)));
        assert_eq!(late.episodes, 2);
        // An actor that died within its first episode begins a later life numbered apart from
        // its first (`LATER_LIFE_IDS`): the 5 steps its first life left are not joined to the
        // new life's first episode, which is counted whole (3 steps), as is the next (7).
        let mut restarted = EpisodeTracker::new(10);
        let base = opr_proto::traj::LATER_LIFE_IDS | 0x1234_0000;
        feed(&mut restarted, five(FIRST_EPISODE_ID, None));
        feed(&mut restarted, five(base + FIRST_EPISODE_ID, Some(2)));
        assert_eq!((restarted.episodes, restarted.recent.back()), (1, Some(&(3.0, 3, false))));
        feed(&mut restarted, five(base + FIRST_EPISODE_ID + 1, Some(4)));
        assert_eq!((restarted.episodes, restarted.recent.back()), (2, Some(&(7.0, 7, false))));
        // An old checkpoint's tracker (without the new fields) still loads.
        let json = serde_json::json!({"window": 10, "running": {}, "recent": [], "episodes": 3});
        assert_eq!(serde_json::from_value::<EpisodeTracker>(json).unwrap().episodes, 3);
    }

    #[test]
    fn a_new_target_resets_the_window_but_not_the_episode_count() {
        let shape = TrajShape { agents: 1, steps: 3, obs_len: 1, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 };
        let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
        for (t, (ep, flags)) in [(1, 0), (1, FLAG_DONE | FLAG_SUCCESS), (2, 0)].into_iter().enumerate() {
            w.set_step(t, 0, ep, &[0.0f32], 0, 2.0, flags, &[0.5, 0.5], &[0.0, 0.0]);
        }
        w.set_bootstrap_obs(0, &[0.0f32]);
        let mut tracker = EpisodeTracker::new(2);
        tracker.observe(&TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap());
        assert_eq!((tracker.episodes, tracker.means()), (1, (4.0, 2.0, 1.0)));
        let json = serde_json::to_string(&tracker).unwrap();
        assert_eq!(serde_json::from_str::<EpisodeTracker>(&json).unwrap(), tracker);
        tracker.reset_window();
        assert_eq!((tracker.episodes, tracker.means(), tracker.full()), (1, (0.0, 0.0, 0.0), false));
    }
}
