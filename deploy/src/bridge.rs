//! `opr bridge`: this host's bridge process (opr-bridge over zenoh), when built with the `cluster`
//! feature; a clear error naming the feature otherwise.

use crate::config::RunConfig;
use anyhow::Result;
use std::sync::atomic::AtomicBool;

#[cfg(feature = "cluster")]
pub fn run(cfg: &RunConfig, stop: &AtomicBool) -> Result<()> {
    use opr_bridge::bridge::{BridgePlan, Side};
    anyhow::ensure!(cfg.cluster.enabled(), "opr bridge needs a [cluster] section in the run config");
    let spec = cfg.run.world.spec();
    let host = cfg.this_host().0;
    let side = if host == 0 { Side::Main } else { Side::Actors };
    let replay_here = host == cfg.cluster.replay_index();
    // A chunk whose recurrent state does not fit the learner's network is dropped before it crosses.
    let plan = BridgePlan { run_id: cfg.run.id.clone(), cluster: cfg.cluster.clone(), side, expect: opr_proto::traj::Expect { state_len: Some(cfg.net().state_len()), ..spec.expect() }, num_targets: spec.num_targets, replay_here };
    tracing::info!("bridge of host {} for run {}", cfg.cluster.host, cfg.run.id);
    opr_bridge::bridge::run(&plan, stop)?;
    Ok(())
}

#[cfg(not(feature = "cluster"))]
pub fn run(_cfg: &RunConfig, _stop: &AtomicBool) -> Result<()> {
    anyhow::bail!("{}", NOT_BUILT)
}

/// Why a cluster config cannot run on this build.
pub const NOT_BUILT: &str = "this opr was built without the `cluster` feature (zenoh): rebuild with `cargo build --release -p opr --features cluster`";

/// Whether this build can bridge hosts.
pub const BUILT: bool = cfg!(feature = "cluster");

#[derive(clap::Args)]
pub struct ToolArgs {
    #[command(subcommand)]
    tool: Tool,
}

#[derive(clap::Subcommand)]
enum Tool {
    /// Join the cluster of CONFIG as host --host and publish malformed trajectories on the run's keys.
    Junk {
        config: std::path::PathBuf,
        #[arg(long)]
        run_id: String,
        #[arg(long)]
        host: String,
        #[arg(long)]
        connect: Vec<String>,
        #[arg(long, default_value_t = 10)]
        rounds: usize,
    },
    /// Raw zenoh baseline of `opr bench cluster`: subscribe with CONFIG's session as --host, listening
    /// on --listen, and print what --count messages took (JSON).
    RawRecv {
        #[command(flatten)]
        session: RawSession,
        #[arg(long)]
        listen: Vec<String>,
        #[arg(long)]
        count: u64,
    },
    /// Raw zenoh baseline of `opr bench cluster`: put --size-byte messages as fast as zenoh takes
    /// them (reliable, back-pressure) until killed.
    RawSend {
        #[command(flatten)]
        session: RawSession,
        #[arg(long)]
        connect: Vec<String>,
        #[arg(long)]
        size: usize,
    },
    /// Relay TCP from --listen to --to, adding --delay-ms each way, for --seconds.
    Relay {
        #[arg(long)]
        listen: String,
        #[arg(long)]
        to: String,
        #[arg(long)]
        delay_ms: u64,
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
    },
}

/// The zenoh session a raw benchmark tool opens: CONFIG's cluster section, as host --host of run --run-id.
#[derive(clap::Args)]
struct RawSession {
    config: std::path::PathBuf,
    #[arg(long)]
    run_id: String,
    #[arg(long)]
    host: String,
}

#[cfg(feature = "cluster")]
impl RawSession {
    fn cluster(&self) -> Result<opr_bridge::ClusterConfig> {
        Ok(RunConfig::load(Some(&self.config), &[format!("run.id={:?}", self.run_id), format!("cluster.host={:?}", self.host)])?.cluster)
    }
}

#[cfg(feature = "cluster")]
pub fn tool(args: ToolArgs) -> Result<std::process::ExitCode> {
    match args.tool {
        Tool::Junk { config, run_id, host, connect, rounds } => {
            let mut cfg = RunConfig::load(Some(&config), &[format!("run.id={run_id:?}"), format!("cluster.host={host:?}")])?;
            // It only connects: the file's listen endpoints are another host's.
            cfg.cluster.listen.clear();
            cfg.cluster.connect.extend(connect);
            let spec = cfg.run.world.spec();
            let n = opr_bridge::tools::publish_junk(&cfg.cluster, &run_id, spec.obs_len, spec.num_actions, rounds)?;
            println!("{n}");
        }
        Tool::RawRecv { session, listen, count } => {
            let cluster = opr_bridge::ClusterConfig { listen, ..session.cluster()? };
            let got = opr_bridge::tools::raw_receive(&cluster, &session.run_id, count)?;
            println!("{}", serde_json::to_string(&got)?);
        }
        Tool::RawSend { session, connect, size } => {
            let cluster = opr_bridge::ClusterConfig { connect, ..session.cluster()? };
            opr_bridge::tools::raw_send(&cluster, &session.run_id, size, &AtomicBool::new(false))?;
        }
        Tool::Relay { listen, to, delay_ms, seconds } => opr_bridge::tools::delay_relay(&listen, &to, std::time::Duration::from_millis(delay_ms), seconds)?,
    }
    Ok(std::process::ExitCode::SUCCESS)
}

#[cfg(not(feature = "cluster"))]
pub fn tool(_args: ToolArgs) -> Result<std::process::ExitCode> {
    anyhow::bail!("{}", NOT_BUILT)
}
