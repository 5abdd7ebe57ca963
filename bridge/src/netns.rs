//! Two simulated hosts on one machine, for the multi-host tests and `opr bench cluster`: each host
//! is a network namespace joined to the other by a veth pair (addresses chosen here), and every
//! process started on it gets its own `/dev/shm` and `/tmp/iceoryx2` (a mount namespace with private
//! tmpfs), so nothing reaches the other host except over the network. Needs root; everything is
//! removed on drop.

use std::path::Path;
use std::process::Command;

/// Hosts `a` (index 0) at 10.78.<k>.1 and `b` (1) at 10.78.<k>.2.
pub struct Hosts {
    ns: [String; 2],
    veth: [String; 2],
    subnet: u32,
}

fn run(cmd: &str, args: &[&str]) -> Result<(), String> {
    let out = Command::new(cmd).args(args).output().map_err(|e| format!("cannot run {cmd}: {e} (install iproute2)"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("`{cmd} {}` failed (simulated hosts need root for network namespaces): {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

impl Hosts {
    /// Creates both namespaces and the link; `tag` keeps concurrent users apart.
    pub fn new(tag: &str) -> Result<Self, String> {
        let pid = std::process::id();
        let hosts = Self {
            ns: [format!("opr-{tag}-a-{pid}"), format!("opr-{tag}-b-{pid}")],
            veth: [format!("va{}", pid % 100_000), format!("vb{}", pid % 100_000)],
            subnet: pid % 200 + 20,
        };
        // From here on, Drop removes whatever was made.
        for n in &hosts.ns {
            run("ip", &["netns", "add", n])?;
            run("ip", &["-n", n, "link", "set", "lo", "up"])?;
        }
        run("ip", &["link", "add", &hosts.veth[0], "type", "veth", "peer", "name", &hosts.veth[1]])?;
        for i in 0..2 {
            run("ip", &["link", "set", &hosts.veth[i], "netns", &hosts.ns[i]])?;
            run("ip", &["-n", &hosts.ns[i], "addr", "add", &format!("{}/24", hosts.addr(i)), "dev", &hosts.veth[i]])?;
            run("ip", &["-n", &hosts.ns[i], "link", "set", &hosts.veth[i], "up"])?;
        }
        Ok(hosts)
    }

    pub fn addr(&self, host: usize) -> String {
        format!("10.78.{}.{}", self.subnet, host + 1)
    }

    /// The network namespace of `host`.
    pub fn ns(&self, host: usize) -> &str {
        &self.ns[host]
    }

    /// `host`'s end of the link (for `tc` and `ip link` in its namespace).
    pub fn veth(&self, host: usize) -> &str {
        &self.veth[host]
    }

    /// Runs `ip ARGS` inside `host`'s namespace (`tc` through `ip netns exec`).
    pub fn ip(&self, host: usize, args: &[&str]) -> Result<(), String> {
        let mut full = vec!["-n", self.ns(host)];
        full.extend_from_slice(args);
        run("ip", &full)
    }

    /// Runs `tc ARGS` inside `host`'s namespace.
    pub fn tc(&self, host: usize, args: &[&str]) -> Result<(), String> {
        let mut full = vec!["netns", "exec", self.ns(host), "tc"];
        full.extend_from_slice(args);
        run("ip", &full)
    }

    /// `program` on `host`, in its network namespace and a fresh mount namespace with private
    /// shared memory (the returned process is `program` itself: every wrapper execs).
    pub fn command(&self, host: usize, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.ns[host], "unshare", "-m", "--propagation", "private", "sh", "-c"])
            .arg("mount -t tmpfs tmpfs /dev/shm && mkdir -p /tmp/iceoryx2 && mount -t tmpfs tmpfs /tmp/iceoryx2 && exec \"$@\"")
            .arg("host")
            .arg(program);
        c
    }

    /// `program` inside the namespaces of the running process `pid`: beside it on its host.
    pub fn beside(pid: u32, program: &Path) -> Command {
        let mut c = Command::new("nsenter");
        c.args(["-t", &pid.to_string(), "-m", "-n", "--"]).arg(program);
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace deletes its end of the veth pair, and with it the other end; a pair
        // made but never moved (a failed start) is deleted where it is.
        for n in &self.ns {
            let _ = Command::new("ip").args(["netns", "del", n]).status();
        }
        let _ = Command::new("ip").args(["link", "del", &self.veth[0]]).stderr(std::process::Stdio::null()).status();
    }
}
