//! A learner whose loss turns non-finite stops with that reason instead of publishing or
//! checkpointing the weights, in the core (no update counted, weights untouched); in the process
//! the values that would overflow the loss never get that far: the chunk is refused and counted,
//! and training goes on.

use opr_learner::a2c::RolloutBatch;
use opr_learner::acer::StoredEpisodeBatch;
use opr_learner::curriculum::{CurriculumConfig, Method};
use opr_learner::learner::{Learner, ReplaySource};
use opr_learner::net::NetConfig;
use opr_learner::worker::{LearnerConfig, LearnerError, LearnerPlan};
use opr_proto::traj::{ObsDtype, TrajKind, TrajShape, TrajView, TrajWriter};
use opr_proto::AlignedBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A finite reward whose square overflows f32: the critic's loss is infinite.
const HUGE: f32 = 3e38;

fn shape() -> TrajShape {
    TrajShape { agents: 2, steps: 4, obs_len: 3, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 }
}

fn chunk(reward: f32, version: u64) -> AlignedBuf {
    let mut buf = AlignedBuf::zeroed(shape().total_len());
    let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape()).unwrap();
    w.set_meta(0, 0, version);
    w.set_agent_ids(&[0, 1]);
    for t in 0..4 {
        for a in 0..2 {
            w.set_step(t, a, 0, &[0.1 * t as f32, -0.2, a as f32], (t % 2) as u8, reward, 0, &[0.5, 0.5], &[0.0, 0.0]);
        }
    }
    for a in 0..2 {
        w.set_bootstrap_obs(a, &[0.0f32; 3]);
    }
    buf
}

fn batch(reward: f32) -> RolloutBatch {
    let buf = chunk(reward, 0);
    let mut b = RolloutBatch::default();
    // The layout alone: a receiver's value checks refuse a reward this large (the process test
    // below), so the core meets one only from a caller that skipped them.
    b.push_chunk(&TrajView::parse_layout(buf.as_bytes(), &opr_proto::traj::Expect::any()).unwrap()).unwrap();
    b
}

fn config() -> LearnerConfig {
    LearnerConfig { rollouts_per_update: 2, solve_return: 0.0, checkpoint_every: 1, ..Default::default() }
}

struct NoReplay;
impl ReplaySource for NoReplay {
    fn sample(&mut self, _: u64, _: u32, _: u64) -> Vec<StoredEpisodeBatch> {
        Vec::new()
    }
}

/// Episodes whose rewards overflow the off-policy critic loss.
struct HugeReplay;
impl ReplaySource for HugeReplay {
    fn sample(&mut self, _: u64, count: u32, _: u64) -> Vec<StoredEpisodeBatch> {
        let ep = StoredEpisodeBatch { obs: vec![0.1; 9], target: 0, actions: vec![0, 1], rewards: vec![HUGE; 2], mu: vec![0.5; 4], q_stored: vec![0.0; 4], terminal: true };
        vec![ep; count as usize]
    }
}

#[test]
fn a_non_finite_on_policy_loss_leaves_the_learner_as_it_was() {
    let net = NetConfig::mlp(3, 2, 1, 8);
    let mut l = Learner::new(net, config(), 1).unwrap();
    l.on_policy_update(&batch(0.5), &mut NoReplay).unwrap();
    let (weights, progress) = (l.model().flat_params().unwrap(), l.progress().clone());
    let e = l.on_policy_update(&batch(HUGE), &mut NoReplay).unwrap_err();
    assert!(matches!(e, LearnerError::NonFinite(_)) && e.is_permanent(), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains("non-finite on-policy loss") && msg.contains("at update 2") && msg.contains("learner.a2c.lr"), "{msg}");
    assert_eq!(l.model().flat_params().unwrap(), weights, "no step was taken");
    assert_eq!(l.progress(), &progress, "no update was counted");
}

#[test]
fn a_non_finite_off_policy_loss_stops_too() {
    let net = NetConfig::mlp(3, 2, 2, 8);
    let curriculum = CurriculumConfig { targets: vec![0, 1], steps_per_target: 1000, method: Method::Gdm, ..Default::default() };
    let mut l = Learner::new(net, LearnerConfig { curriculum, ..config() }, 1).unwrap();
    // Poisson(2) draws no off-policy update now and then: the first that runs fails.
    let msg = (0..20).find_map(|_| l.on_policy_update(&batch(0.5), &mut HugeReplay).err()).expect("an off-policy update ran").to_string();
    assert!(msg.contains("non-finite off-policy loss"), "{msg}");
    assert_eq!(l.progress().off_policy_updates, 0);
}

#[test]
fn config_values_that_cannot_train_are_refused_before_the_first_update() {
    let net = NetConfig::mlp(3, 2, 1, 8);
    for (edit, key) in [(f64::NAN, "learner.a2c.lr"), (-1.0, "learner.a2c.lr")] {
        let mut c = config();
        c.a2c.lr = edit;
        let e = Learner::new(net, c, 1).err().unwrap();
        assert!(e.is_permanent() && e.to_string().contains(key), "{e}");
    }
    let mut c = config();
    c.a2c.gamma = 2.0;
    assert!(Learner::new(net, c, 1).err().unwrap().to_string().contains("learner.a2c.gamma"));
    let unresolved = LearnerConfig { rollouts_per_update: 0, ..config() };
    assert!(Learner::new(net, unresolved, 1).err().unwrap().to_string().contains("learner.rollouts_per_update"));
}

fn wait_until(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn checkpoint_updates(dir: &std::path::Path) -> Option<u64> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("checkpoint.json")).ok()?).ok()?;
    v["updates"].as_u64()
}

/// In the process, a chunk whose reward would overflow the loss never reaches it: the learner
/// refuses the chunk as it refuses NaN (counted), and goes on training and checkpointing on the
/// next good one (a finite 3e38 used to stop the run for good).
#[test]
fn the_process_refuses_a_chunk_whose_reward_would_overflow_the_loss_and_trains_on() {
    let run_id = format!("learner-nonfinite-{}", std::process::id());
    let dir = tempfile::tempdir().unwrap();
    let net = NetConfig::mlp(3, 2, 1, 8);
    let plan = LearnerPlan { run_id: run_id.clone(), run_dir: dir.path().to_path_buf(), seed: 1, net, config: config(), resume: false };
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let learner = std::thread::spawn({
        let (plan, stop) = (plan.clone(), stop.clone());
        move || opr_learner::worker::run(&plan, &stop)
    });
    let bus = opr_proto::bus::Bus::open(&run_id, "test").unwrap();
    let params = bus.params_subscriber().unwrap();
    // The learner's first parameters mean its chunk subscriber is up.
    wait_until("the learner's first parameters", Duration::from_secs(20), || params.receive().ok().flatten().is_some());
    let traj = bus.traj_publisher(shape().total_len()).unwrap();
    let send = |reward: f32| {
        let buf = chunk(reward, 0);
        opr_proto::bus::send_in_place(&traj, buf.len(), |b| {
            b.copy_from_slice(buf.as_bytes());
            Ok::<(), std::convert::Infallible>(())
        })
        .unwrap()
        .unwrap();
    };
    send(0.5);
    wait_until("the checkpoint of update 1", Duration::from_secs(20), || checkpoint_updates(dir.path()) == Some(1));
    send(HUGE);
    send(0.5);
    wait_until("the checkpoint of update 2", Duration::from_secs(20), || checkpoint_updates(dir.path()) == Some(2));
    stop.store(true, Ordering::Relaxed);
    let result = learner.join().unwrap();
    opr_proto::bus::remove_run_files(&run_id);

    result.expect("the run ends as told, not on the refused chunk");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["rejected"].as_u64(), Some(1), "{summary}");
    assert_eq!(summary["updates"].as_u64(), Some(2), "{summary}");
}
