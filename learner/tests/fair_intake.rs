//! The learner takes chunks in the order they came, whichever actor process sent them. iceoryx2
//! hands a subscriber its samples publisher by publisher, always starting with the same one: a
//! learner that stopped reading at a full batch left a later publisher's chunk waiting for as long
//! as the first publisher kept one queued (a remote host's chunks 3–6 updates old in some runs).

use opr_learner::net::NetConfig;
use opr_learner::worker::{LearnerConfig, LearnerPlan};
use opr_proto::bus::{send_in_place, Bus, BytesPublisher};
use opr_proto::traj::{ObsDtype, TrajKind, TrajShape, TrajWriter};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn shape() -> TrajShape {
    TrajShape { agents: 2, steps: 4, obs_len: 3, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 }
}

/// One chunk of actor process `actor` (two agents: one update's worth).
fn send_chunk(publisher: &BytesPublisher, actor: u32) {
    send_in_place(publisher, shape().total_len(), |buf| {
        let mut w = TrajWriter::new(buf, TrajKind::Chunk, shape()).unwrap();
        w.set_meta(0, actor, 0);
        w.set_agent_ids(&[2 * actor, 2 * actor + 1]);
        for t in 0..4 {
            for a in 0..2 {
                w.set_step(t, a, 0, &[0.1 * t as f32, -0.2, a as f32], (t % 2) as u8, 0.5, 0, &[0.5, 0.5], &[0.0, 0.0]);
            }
        }
        for a in 0..2 {
            w.set_bootstrap_obs(a, &[0.0f32; 3]);
        }
        Ok::<(), std::convert::Infallible>(())
    })
    .unwrap()
    .unwrap();
}

#[test]
fn two_publishers_that_keep_chunks_queued_are_trained_on_alike() {
    let run_id = format!("learner-fair-{}", std::process::id());
    let dir = tempfile::tempdir().unwrap();
    let config = LearnerConfig { rollouts_per_update: 2, solve_return: 0.0, ..Default::default() };
    let plan = LearnerPlan { run_id: run_id.clone(), run_dir: dir.path().to_path_buf(), seed: 1, net: NetConfig::mlp(3, 2, 1, 64), config, resume: false };
    let stop = Arc::new(AtomicBool::new(false));
    let learner = std::thread::spawn({
        let (plan, stop) = (plan.clone(), stop.clone());
        move || opr_learner::worker::run(&plan, &stop)
    });
    let bus = Bus::open(&run_id, "test").unwrap();
    let params = bus.params_subscriber().unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    while params.receive().ok().flatten().is_none() {
        assert!(Instant::now() < deadline, "no parameters from the learner");
        std::thread::sleep(Duration::from_millis(5));
    }
    // Two actor processes, each keeping 4 chunks in flight (as with `actor.max_inflight` 4) and
    // topping up at once, so that both always have chunks queued when the learner reads.
    let publishers = [bus.traj_publisher(shape().total_len()).unwrap(), bus.traj_publisher(shape().total_len()).unwrap()];
    let credits = bus.credits_subscriber().unwrap();
    std::thread::sleep(Duration::from_millis(200)); // the learner's subscriber connects to both
    let (mut sent, mut consumed) = ([0u64; 2], [0u64; 2]);
    let deadline = Instant::now() + Duration::from_secs(30);
    while consumed.iter().sum::<u64>() < 200 && Instant::now() < deadline {
        if let Ok(Some(c)) = credits.receive() {
            consumed = [c.consumed[0], c.consumed[1]];
        }
        for (actor, p) in publishers.iter().enumerate() {
            while sent[actor] < consumed[actor] + 4 {
                send_chunk(p, actor as u32);
                sent[actor] += 1;
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    learner.join().unwrap().unwrap();
    opr_proto::bus::remove_run_files(&run_id);
    assert!(consumed.iter().sum::<u64>() >= 200, "the learner trained on only {consumed:?} chunks in 30 s");
    // Taken in the order they came, the two alternate; taken publisher by publisher, the second
    // would get none while the first has one queued.
    assert!(consumed.iter().all(|&n| n >= 60), "trained on unevenly: {consumed:?} chunks of the two publishers");
}
