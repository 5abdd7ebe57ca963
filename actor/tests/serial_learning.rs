//! The serial runner's check: the same pool and update the processes use, in one process, learn
//! CartPole. (The multi-process run is tested end to end in tests/.)

use opr_actor::pool::{AgentPool, Policy};
use opr_actor::world::make_world;
use opr_learner::a2c::{A2c, A2cConfig, RolloutBatch};
use opr_learner::net::{Model, NetConfig};
use opr_proto::traj::{Expect, TrajKind, TrajView, TrajWriter};
use opr_proto::AlignedBuf;

#[test]
fn a2c_learns_cartpole_in_one_process() {
    let seed = 7;
    let agents = 32;
    let steps = 20;
    let worlds: Vec<Box<dyn opr_actor::world::World>> = (0..agents).map(|_| make_world("cartpole").unwrap()).collect();
    let mut pool = AgentPool::new(Box::new(worlds), (0..agents as u32).collect(), seed, 0).unwrap();
    let spec = pool.spec();
    let cfg = NetConfig::mlp(spec.obs_len, spec.num_actions, 1, 64);
    let model = Model::new(cfg, seed).unwrap();
    let mut a2c = A2c::new(&model, A2cConfig::default()).unwrap();
    let policy_model = Model::new(cfg, seed).unwrap();
    let mut policy = Policy::new(policy_model);
    let shape = pool.chunk_shape(steps, cfg.state_len());
    let mut buf = AlignedBuf::zeroed(shape.total_len());
    let mut returns: Vec<f32> = Vec::new();
    let mut batch = RolloutBatch::default();
    let t0 = std::time::Instant::now();
    for update in 0..3000 {
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
        pool.rollout(&policy, &mut w, 0).unwrap();
        for ep in pool.take_finished() {
            returns.push(ep.episode_return);
            pool.recycle(ep);
        }
        let view = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
        batch.clear();
        batch.push_chunk(&view).unwrap();
        let s = a2c.update(&model, &batch, None).unwrap();
        policy.load_flat(&model.flat_params().unwrap()).unwrap();
        policy.version += 1;
        let last20 = returns.iter().rev().take(20).sum::<f32>() / 20.0;
        if update % 100 == 0 {
            eprintln!("update {update} steps {} eps {} last20 {last20:.1} ent {:.3} v {:.3} gn {:.2} {:?}", pool.env_steps, returns.len(), s.entropy, s.value_loss, s.grad_norm, t0.elapsed());
        }
        if returns.len() >= 20 && last20 >= 475.0 {
            eprintln!("solved at update {update}, {} env steps", pool.env_steps);
            assert!(pool.env_steps <= 1_500_000);
            return;
        }
    }
    panic!("CartPole not solved within 3000 updates ({} env steps)", pool.env_steps);
}
