//! Benchmarks (filled in below).
use anyhow::Result;
use clap::Args;
use std::process::ExitCode;

#[derive(Args)]
pub struct BenchArgs {}
#[derive(Args)]
pub struct PeerArgs {}
pub fn run(_a: BenchArgs) -> Result<ExitCode> { anyhow::bail!("bench: not built yet") }
pub fn peer(_a: PeerArgs) -> Result<ExitCode> { anyhow::bail!("bench: not built yet") }
