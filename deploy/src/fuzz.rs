//! `opr fuzz`: every decoder on mutated messages (bit flips, byte writes, header fields set to edge
//! values, truncation, extension, random bytes), in this process; a panic is a failure. The MCAP
//! recovery path gets the same treatment on a real episode log, and the protobuf episode record
//! inside it on its own (a chunk's CRC stops most damage before it reaches that decoder). Prints inputs, accepted and
//! rejected counts per decoder.

use anyhow::{bail, Result};
use clap::Args;
use opr_proto::control::{Control, Phase};
use opr_proto::params::{params_len, write_params, ParamsView};
use opr_proto::sample::{parse_reply, write_reply_header, SampleRequest, REPLY_START};
use opr_proto::stats::StatsRequest;
use opr_proto::traj::{Expect, ObsDtype, TrajKind, TrajShape, TrajView, TrajWriter};
use opr_proto::AlignedBuf;
use serde_json::{json, Value};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::process::ExitCode;

#[derive(Args)]
pub struct FuzzArgs {
    /// Inputs per decoder.
    #[arg(long, default_value_t = 1_000_000)]
    inputs: u64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One mutation of `seed` (sometimes several stacked).
fn mutate(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..1 + rng.below(3) {
        match rng.below(8) {
            0 if !b.is_empty() => {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
            1 if !b.is_empty() => {
                let i = rng.below(b.len());
                b[i] = rng.next() as u8;
            }
            2 if b.len() >= 4 => {
                // A header-ish u32 set to an edge value.
                let i = rng.below(b.len().min(64) - 3) & !3;
                let v: u32 = [0, 1, u32::MAX, 0x8000_0000, b.len() as u32, (b.len() as u32).wrapping_add(8), 0x7fc0_0000][rng.below(7)];
                b[i..i + 4].copy_from_slice(&v.to_ne_bytes());
            }
            3 => b.truncate(rng.below(b.len() + 1)),
            4 => b.extend((0..rng.below(64)).map(|_| rng.next() as u8)),
            5 if b.len() >= 4 => {
                // A float somewhere set to NaN/inf.
                let i = rng.below(b.len() - 3) & !3;
                let v = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0, 2.0][rng.below(5)];
                b[i..i + 4].copy_from_slice(&v.to_ne_bytes());
            }
            6 => b = (0..rng.below(512)).map(|_| rng.next() as u8).collect(),
            _ => {}
        }
    }
    b
}

fn traj_seed(kind: TrajKind) -> AlignedBuf {
    // A chunk carries a recurrent state (so its header field and section are fuzzed too).
    let state_len = if kind == TrajKind::Chunk { 4 } else { 0 };
    let shape = TrajShape { agents: if kind == TrajKind::Chunk { 2 } else { 1 }, steps: 5, obs_len: 3, obs_dtype: ObsDtype::F32, num_actions: 3, state_len };
    let mut buf = AlignedBuf::zeroed(shape.total_len());
    let mut w = TrajWriter::new(buf.as_mut_bytes(), kind, shape).expect("shape fits");
    w.set_meta(1, 0, 9);
    if kind == TrajKind::Episode {
        // An episode's summary is its rewards' sum (checked).
        w.set_episode_summary(5.0, 5.0, false);
    }
    for t in 0..5 {
        for a in 0..shape.agents {
            w.set_step(t, a, 1, &[0.1f32, 0.2, 0.3], 2, 1.0, 0, &[0.2, 0.3, 0.5], &[0.0, 1.0, 2.0]);
        }
    }
    for a in 0..shape.agents.min(state_len) {
        w.set_initial_state(a, &[0.5; 4]);
    }
    buf
}

fn typed_bytes<T: Copy>(v: &T) -> Vec<u8> {
    // SAFETY: T is a plain repr(C) message; its bytes are read, not interpreted.
    unsafe { std::slice::from_raw_parts(v as *const T as *const u8, std::mem::size_of::<T>()) }.to_vec()
}

/// Reads a typed message from bytes the way a receiver sees them: exactly its size or refused.
fn typed_from<T: Copy>(b: &[u8]) -> Option<T> {
    (b.len() == std::mem::size_of::<T>()).then(|| unsafe { std::ptr::read_unaligned(b.as_ptr() as *const T) })
}

pub fn run(a: FuzzArgs) -> Result<ExitCode> {
    let expect = Expect { num_targets: Some(4), ..Expect::any() };
    let chunk = traj_seed(TrajKind::Chunk);
    let episode = traj_seed(TrajKind::Episode);
    let mut params = AlignedBuf::zeroed(params_len(16));
    write_params(params.as_mut_bytes(), 3, 0xabc, opr_proto::params::Behaviour::SamplePolicy, &[0.5; 16]);
    let mut reply = AlignedBuf::zeroed(REPLY_START + episode.len());
    write_reply_header(reply.as_mut_bytes(), 1, 0);
    reply.as_mut_bytes()[REPLY_START..].copy_from_slice(episode.as_bytes());
    let control = typed_bytes(&Control::new(Phase::Train, 1, 5));
    let sample_req = typed_bytes(&SampleRequest::new(3, 8, 1));
    let stats_req = typed_bytes(&StatsRequest::new());
    let mcap_seed = mcap_log_seed()?;
    let mut record = Vec::new();
    opr_replay::episode_record::encode(7, (3, 9), &TrajView::parse(episode.as_bytes(), &Expect::any())?, &mut record);

    type Decoder<'a> = (&'a str, Vec<u8>, Box<dyn Fn(&[u8]) -> bool + 'a>);
    let decoders: Vec<Decoder> = vec![
        ("traj_chunk", chunk.as_bytes().to_vec(), Box::new(|b| TrajView::parse(AlignedBuf::from_bytes(b).as_bytes(), &expect).is_ok())),
        ("traj_episode", episode.as_bytes().to_vec(), Box::new(|b| TrajView::parse(AlignedBuf::from_bytes(b).as_bytes(), &expect).is_ok())),
        // The bridge's check of a frame's header before its loan: never refuses what parses.
        ("traj_prefix", chunk.as_bytes().to_vec(), Box::new(|b| {
            let ok = TrajView::check_prefix(&b[..b.len().min(opr_proto::traj::TrajShape::HEADER_END)], b.len(), &expect).is_ok();
            assert!(ok || TrajView::parse(AlignedBuf::from_bytes(b).as_bytes(), &expect).is_err(), "check_prefix refused a message that parses");
            ok
        })),
        ("params", params.as_bytes().to_vec(), Box::new(|b| ParamsView::parse(AlignedBuf::from_bytes(b).as_bytes(), Some(0xabc)).is_ok())),
        ("sample_reply", reply.as_bytes().to_vec(), Box::new(|b| parse_reply(AlignedBuf::from_bytes(b).as_bytes(), &expect).is_ok())),
        ("control", control, Box::new(|b| typed_from::<Control>(b).is_some_and(|c| c.validate(4).is_ok()))),
        ("sample_request", sample_req, Box::new(|b| typed_from::<SampleRequest>(b).is_some_and(|r| r.validate().is_ok()))),
        ("stats_request", stats_req, Box::new(|b| typed_from::<StatsRequest>(b).is_some_and(|r| r.validate().is_ok()))),
        ("episode_record", record, Box::new(|b| opr_replay::episode_record::decode(b).is_ok())),
        ("mcap_recovery", mcap_seed, Box::new(|b| {
            let mut recs = Vec::new();
            let mut rep = opr_replay::persist::SegmentReport::default();
            opr_replay::persist::read_segment(b, &mut recs, &mut rep);
            rep.torn_tail.is_none() && rep.damaged.is_empty()
        })),
    ];
    let mut out = serde_json::Map::new();
    let mut failed = false;
    let t0 = std::time::Instant::now();
    for (name, seed, decode) in &decoders {
        let n = a.inputs;
        let mut rng = Rng(a.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
        let (mut accepted, mut panics) = (0u64, 0u64);
        assert!(decode(seed), "{name}: the unmutated seed must decode");
        for _ in 0..n {
            let input = mutate(&mut rng, seed);
            match catch_unwind(AssertUnwindSafe(|| decode(&input))) {
                Ok(true) => accepted += 1,
                Ok(false) => {}
                Err(_) => panics += 1,
            }
        }
        failed |= panics > 0;
        out.insert(name.to_string(), json!({"inputs": n, "accepted": accepted, "rejected": n - accepted - panics, "panics": panics}));
    }
    out.insert("seconds".into(), json!(t0.elapsed().as_secs_f64()));
    let v = Value::Object(out);
    if a.json {
        println!("{}", serde_json::to_string(&v)?);
    } else {
        for (k, r) in v.as_object().into_iter().flatten() {
            println!("{k:<16} {r}");
        }
    }
    if failed {
        bail!("a decoder panicked");
    }
    Ok(ExitCode::SUCCESS)
}

/// A small real episode log (targets, episodes, evictions) to mutate.
fn mcap_log_seed() -> Result<Vec<u8>> {
    use opr_replay::store::{EpisodeStore, Retention, StoreEvent};
    let dir = std::env::temp_dir().join(format!("opr-fuzz-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut log = opr_replay::persist::EpisodeLog::create(&dir)?;
    let mut store = EpisodeStore::new(Retention::Fifo, 2, 0);
    for _ in 0..4 {
        let ep = traj_seed(TrajKind::Episode);
        store.offer(&TrajView::parse(ep.as_bytes(), &Expect::any())?)?;
        for e in store.take_journal() {
            let bytes = match e {
                StoreEvent::Stored { seq, target, .. } => store.episode_bytes(target, seq).map(<[u8]>::to_vec),
                _ => None,
            };
            log.append(&e, bytes.as_deref())?;
        }
    }
    let path = log.path().to_path_buf();
    log.finish()?;
    let bytes = std::fs::read(&path)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(bytes)
}
