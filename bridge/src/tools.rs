//! Tools for testing a cluster as an operator would: a hostile host that publishes malformed
//! trajectories straight onto the run's zenoh keys, and a TCP relay that adds latency (this kind of
//! machine's kernel has no `netem`).

use crate::bridge::{key, zenoh_config, BridgeError};
use crate::config::ClusterConfig;
use crate::measure::Received;
use opr_proto::traj::{ObsDtype, TrajKind, TrajShape, TrajWriter};
use opr_proto::AlignedBuf;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// A well-formed one-agent chunk of `shape`, to be spoiled.
fn valid_chunk(shape: TrajShape) -> AlignedBuf {
    let mut buf = AlignedBuf::zeroed(shape.total_len());
    let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).expect("shape fits");
    let obs = vec![0.0f32; shape.obs_len];
    let uniform = vec![1.0 / shape.num_actions as f32; shape.num_actions];
    let zeros = vec![0.0f32; shape.num_actions];
    for t in 0..shape.steps {
        w.set_step(t, 0, 0, &obs, 0, 1.0, 0, &uniform, &zeros);
    }
    w.set_bootstrap_obs(0, &obs);
    buf
}

/// Publishes `rounds` × 4 malformed messages on the run's `traj` and `episodes` keys (bad magic,
/// NaN reward, truncated, random bytes) as a host that joined the cluster would. Returns how many.
pub fn publish_junk(cluster: &ClusterConfig, run_id: &str, obs_len: usize, num_actions: usize, rounds: usize) -> Result<usize, BridgeError> {
    let session = zenoh::open(zenoh_config(cluster)?).wait().map_err(crate::bridge::z)?;
    let traj = crate::bridge::publisher(&session, run_id, "traj", CongestionControl::Block)?;
    let episodes = crate::bridge::publisher(&session, run_id, "episodes", CongestionControl::Block)?;
    // Declarations take a moment to reach the other side.
    std::thread::sleep(Duration::from_secs(2));
    let shape = TrajShape { agents: 1, steps: 20, obs_len, obs_dtype: ObsDtype::F32, num_actions, state_len: 0 };
    let layout = shape.layout();
    let good = valid_chunk(shape);
    let mut sent = 0;
    for r in 0..rounds {
        let mut bad_magic = good.as_bytes().to_vec();
        bad_magic[0] ^= 0xff;
        let mut nan = good.as_bytes().to_vec();
        nan[layout.rewards..layout.rewards + 4].copy_from_slice(&f32::NAN.to_ne_bytes());
        let truncated = good.as_bytes()[..good.as_bytes().len() / 2].to_vec();
        let noise: Vec<u8> = (0..256u32).map(|i| (i.wrapping_mul(2_654_435_761).wrapping_add(r as u32) >> 13) as u8).collect();
        // Three in the bridges' framing (one batch each), the noise as it is (no batch header). The
        // NaN chunk goes where chunks go: on the episodes topic the bridge refuses a chunk by its
        // header's kind before it reads a value.
        let framed = |m: &[u8]| {
            let mut b = crate::batch::BatchWriter::default();
            b.push(m);
            b.take()
        };
        for (m, publisher) in [(framed(&bad_magic), &traj), (framed(&nan), &traj), (framed(&truncated), &episodes), (noise, &episodes)] {
            publisher.put(m).wait().map_err(crate::bridge::z)?;
            sent += 1;
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    let _ = session.close().wait();
    Ok(sent)
}

/// Forwards TCP connections from `listen` to `to`, holding every byte `delay` in each direction,
/// until `seconds` have passed.
pub fn delay_relay(listen: &str, to: &str, delay: Duration, seconds: f64) -> std::io::Result<()> {
    let listener = TcpListener::bind(listen)?;
    listener.set_nonblocking(true)?;
    let until = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < until {
        match listener.accept() {
            Ok((inbound, _)) => {
                inbound.set_nonblocking(false)?;
                // The far side may not listen yet: drop this connection, the client retries.
                let Ok(outbound) = TcpStream::connect(to) else { continue };
                for (from, into) in [(inbound.try_clone()?, outbound.try_clone()?), (outbound, inbound)] {
                    std::thread::spawn(move || pipe_delayed(from, into, delay));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// One direction of the relay: a reader stamps what arrives, a writer sends it once it is due. The
/// queue between them is bounded, so a stalled far side stalls the near one, as a real link does.
fn pipe_delayed(mut from: TcpStream, into: TcpStream, delay: Duration) {
    let (tx, rx) = mpsc::sync_channel::<(Instant, Vec<u8>)>(64);
    let writer = std::thread::spawn(move || {
        let mut into = into;
        for (due, bytes) in rx {
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            if into.write_all(&bytes).is_err() {
                break;
            }
        }
        let _ = into.shutdown(std::net::Shutdown::Write);
    });
    let mut buf = vec![0u8; 64 << 10];
    while let Ok(n) = from.read(&mut buf) {
        if n == 0 || tx.send((Instant::now() + delay, buf[..n].to_vec())).is_err() {
            break;
        }
    }
    drop(tx);
    let _ = writer.join();
}

/// The raw benchmark's topic, beside the run's own.
const BENCH_TOPIC: &str = "bench/raw";

/// Raw zenoh's side of `opr bench cluster`: subscribes on the run's bench key with the session the
/// cluster config gives and counts `count` messages (the baseline the bridge is compared with).
pub fn raw_receive(cluster: &ClusterConfig, run_id: &str, count: u64) -> Result<Received, BridgeError> {
    let session = zenoh::open(zenoh_config(cluster)?).wait().map_err(crate::bridge::z)?;
    let sub = session.declare_subscriber(key(run_id, BENCH_TOPIC)).wait().map_err(crate::bridge::z)?;
    let got = Received::measure(count, Duration::from_secs(30), || match sub.recv_timeout(Duration::from_millis(100)) {
        Ok(Some(s)) => Ok(Some(s.payload().len())),
        Ok(None) => Ok(None),
        Err(e) => Err(e.to_string()),
    });
    let _ = session.close().wait();
    got.map_err(BridgeError::Zenoh)
}

/// Puts `size`-byte messages on the run's bench key as fast as zenoh takes them (reliable,
/// back-pressure, as the bridge sends chunks), until `stop` is set.
pub fn raw_send(cluster: &ClusterConfig, run_id: &str, size: usize, stop: &std::sync::atomic::AtomicBool) -> Result<u64, BridgeError> {
    let session = zenoh::open(zenoh_config(cluster)?).wait().map_err(crate::bridge::z)?;
    let publisher = crate::bridge::publisher(&session, run_id, BENCH_TOPIC, CongestionControl::Block)?;
    let payload = vec![7u8; size];
    let mut sent = 0u64;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        // No subscriber yet: wait for one rather than spin on the CPU the receiver needs.
        if !publisher.matching_status().wait().map_err(crate::bridge::z)?.matching() {
            std::thread::sleep(Duration::from_millis(10));
            continue;
        }
        for _ in 0..64 {
            publisher.put(payload.clone()).wait().map_err(crate::bridge::z)?;
            sent += 1;
        }
    }
    let _ = session.close().wait();
    Ok(sent)
}
