//! The `[cluster]` section of a run config: which hosts take part, how many agents each runs, and
//! how their bridges reach each other (zenoh mode, endpoints, TLS, authentication, access control).
//! One file serves every host; each host says which one it is (`cluster.host`, `opr up --host`).

use opr_proto::ConfigError;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// zenoh's session mode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    #[default]
    Peer,
    Client,
    Router,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
            Self::Router => "router",
        }
    }
}

/// One host of the cluster. Agents are numbered across hosts in list order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostEntry {
    pub name: String,
    /// Agents this host's actor processes run.
    pub agents: usize,
}

/// The most actor processes one host runs: a process's run-wide index is host × this + local.
pub const MAX_ACTOR_PROCS_PER_HOST: usize = opr_proto::status::ACTOR_PROCS_PER_HOST as usize;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterConfig {
    /// This host's name (one of `hosts`); usually given per machine with `opr up --host NAME`.
    pub host: String,
    /// Every host, the main one (the learner's) first.
    pub hosts: Vec<HostEntry>,
    /// The host that runs the replay server (one of `hosts`); empty: the main host. On another
    /// host, episodes, statuses, stats queries and the learner's sample requests cross to it.
    pub replay_host: String,
    pub mode: Mode,
    /// zenoh endpoints this host listens on, e.g. `tcp/10.0.0.1:7447` or `tls/10.0.0.1:7447`.
    pub listen: Vec<String>,
    /// zenoh endpoints this host connects to (`opr up --connect` adds one).
    pub connect: Vec<String>,
    /// TLS (for `tls/` endpoints): the CA that signs every host's certificate, this host's
    /// certificate and key, and whether the listening side demands a client certificate too.
    pub tls_ca: PathBuf,
    pub tls_cert: PathBuf,
    pub tls_key: PathBuf,
    pub tls_mutual: bool,
    /// zenoh user/password authentication: this host's credentials, and (listening side) the
    /// dictionary file of `user:password` lines it accepts.
    pub user: String,
    pub password: String,
    pub user_dictionary: PathBuf,
    /// zenoh access control: a JSON5 file holding zenoh's `access_control` object.
    pub access_control: PathBuf,
    /// The main host starts its learner once every other host's bridge has joined, or after this
    /// many seconds (then without the missing ones, which join when they come; 0: no wait). A run
    /// shorter than a host's start-up would otherwise end before that host took part, and the
    /// host, never told to stop, would wait for the main host forever.
    #[serde(default = "default_wait_for_hosts_s")]
    pub wait_for_hosts_s: u64,
}

fn default_wait_for_hosts_s() -> u64 {
    120
}

impl ClusterConfig {
    pub fn enabled(&self) -> bool {
        !self.hosts.is_empty()
    }

    /// This host's position in `hosts`.
    pub fn host_index(&self) -> Option<usize> {
        self.hosts.iter().position(|h| h.name == self.host)
    }

    /// The replay server's position in `hosts` (0, the main host, unless `replay_host` names another).
    pub fn replay_index(&self) -> usize {
        self.hosts.iter().position(|h| h.name == self.replay_host).unwrap_or(0)
    }

    /// Agents of all hosts.
    pub fn total_agents(&self) -> usize {
        self.hosts.iter().map(|h| h.agents).sum()
    }

    /// The first run-wide agent id of host `index`.
    pub fn first_agent(&self, index: usize) -> usize {
        self.hosts[..index].iter().map(|h| h.agents).sum()
    }

    /// The hosts other than this one that are not present, by the bridge's counts of joins and
    /// leaves per host index.
    pub fn absent_hosts(&self, joins: &[u32], leaves: &[u32]) -> Vec<&str> {
        let this = self.host_index();
        let present = |i: usize| joins.get(i).copied().unwrap_or(0) > leaves.get(i).copied().unwrap_or(0);
        self.hosts.iter().enumerate().filter(|&(i, _)| Some(i) != this && !present(i)).map(|(_, h)| h.name.as_str()).collect()
    }

    /// Checks names, agent counts and that TLS settings come together; the message names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !self.enabled() {
            return Ok(());
        }
        let mut seen = std::collections::HashSet::new();
        for h in &self.hosts {
            if h.name.is_empty() || !h.name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') {
                return Err(ConfigError::new("cluster.hosts", format!("host name {:?} may hold only letters, digits, '-' and '_'", h.name)));
            }
            if !seen.insert(&h.name) {
                return Err(ConfigError::new("cluster.hosts", format!("host {:?} appears twice", h.name)));
            }
        }
        if self.host_index().is_none() {
            let names: Vec<&str> = self.hosts.iter().map(|h| h.name.as_str()).collect();
            return Err(ConfigError::new("cluster.host", format!("{:?} is not one of cluster.hosts {names:?}; say which host this is with `opr up --host NAME`", self.host)));
        }
        if !self.replay_host.is_empty() && !self.hosts.iter().any(|h| h.name == self.replay_host) {
            let names: Vec<&str> = self.hosts.iter().map(|h| h.name.as_str()).collect();
            return Err(ConfigError::new("cluster.replay_host", format!("{:?} is not one of cluster.hosts {names:?}", self.replay_host)));
        }
        if self.total_agents() == 0 {
            return Err(ConfigError::new("cluster.hosts", "no host runs any agent"));
        }
        let tls = [&self.tls_ca, &self.tls_cert, &self.tls_key].iter().filter(|p| !p.as_os_str().is_empty()).count();
        if tls != 0 && tls != 3 {
            return Err(ConfigError::new("cluster.tls_ca`, `cluster.tls_cert`, `cluster.tls_key", "give all three (or none)"));
        }
        let tls_endpoints = self.listen.iter().chain(&self.connect).any(|e| e.starts_with("tls/"));
        if tls_endpoints && tls == 0 {
            return Err(ConfigError::new("cluster.listen`/`cluster.connect", "tls/ endpoints need cluster.tls_ca, tls_cert and tls_key"));
        }
        if self.password.is_empty() != self.user.is_empty() {
            return Err(ConfigError::new("cluster.user` and `cluster.password", "give both (or neither)"));
        }
        for e in self.listen.iter().chain(&self.connect) {
            if !(e.starts_with("tcp/") || e.starts_with("tls/")) {
                return Err(ConfigError::new("cluster.listen`/`cluster.connect", format!("endpoint {e:?} is not tcp/HOST:PORT or tls/HOST:PORT")));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_replay_host_is_one_of_the_hosts_and_by_default_the_main_one() {
        let hosts = vec![HostEntry { name: "a".into(), agents: 16 }, HostEntry { name: "r".into(), agents: 0 }];
        let mut c = ClusterConfig { host: "r".into(), hosts, ..Default::default() };
        c.validate().unwrap();
        assert_eq!(c.replay_index(), 0);
        c.replay_host = "r".into();
        c.validate().unwrap();
        assert_eq!(c.replay_index(), 1);
        c.replay_host = "x".into();
        let e = c.validate().unwrap_err();
        assert_eq!(e.key, "cluster.replay_host");
        assert!(e.problem.contains("\"x\"") && e.problem.contains("\"r\""), "{e}");
    }

    #[test]
    fn a_host_is_absent_until_it_joined_more_often_than_it_left_and_this_host_never_is() {
        let hosts = ["a", "b", "c"].map(|n| HostEntry { name: n.into(), agents: 1 }).to_vec();
        let c = ClusterConfig { host: "a".into(), hosts, ..Default::default() };
        assert_eq!(c.absent_hosts(&[0, 0, 0], &[0, 0, 0]), ["b", "c"]);
        assert_eq!(c.absent_hosts(&[1, 1, 2], &[0, 1, 1]), ["b"]);
        assert!(c.absent_hosts(&[0, 2, 1], &[0, 1, 0]).is_empty());
    }

    #[test]
    fn a_cluster_section_waits_two_minutes_for_its_hosts_unless_told_otherwise() {
        let c: ClusterConfig = toml::from_str(r#"hosts = [{ name = "a", agents = 1 }]"#).unwrap();
        assert_eq!(c.wait_for_hosts_s, 120);
        let c: ClusterConfig = toml::from_str("wait_for_hosts_s = 0").unwrap();
        assert_eq!(c.wait_for_hosts_s, 0);
    }
}
