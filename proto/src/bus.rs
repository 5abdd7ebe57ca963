//! The one place that opens iceoryx2 services. Every process opens a topic through the same function
//! here, so the QoS (buffer sizes, overflow, history) of a service is defined once: iceoryx2 treats
//! the QoS given at open time as minimum requirements and refuses mismatches.
//!
//! All files of a run live under the iceoryx2 prefix `opr_<run>_`, so two runs on one host never meet,
//! and [`remove_run_files`] can delete what a run left behind.

use crate::control::{Control, Credits};
use crate::sample::SampleRequest;
use crate::stats::{StatsReply, StatsRequest};
use crate::status::ProcessStatus;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{client::Client, server::Server};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use std::time::Duration;

pub type Ipc = ipc::Service;
pub type BytesPublisher = Publisher<Ipc, [u8], ()>;
pub type BytesSubscriber = Subscriber<Ipc, [u8], ()>;
pub type SampleClient = Client<Ipc, SampleRequest, (), [u8], ()>;
pub type SampleServer = Server<Ipc, SampleRequest, (), [u8], ()>;
pub type StatsClient = Client<Ipc, StatsRequest, (), StatsReply, ()>;
pub type StatsServer = Server<Ipc, StatsRequest, (), StatsReply, ()>;
pub type GymClient = Client<Ipc, [u8], (), [u8], ()>;

/// The most processes of one run that can hold a port on one service (actors, restarts, tools).
const MAX_PORTS: usize = 256;
/// Status samples a subscriber holds between two reads.
const STATUS_BUFFER: usize = 64;

#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("run id {0:?} is not usable as a shared-memory prefix (use letters, digits, '-', '_')")]
    BadRunId(String),
    #[error("iceoryx2 {what}: {detail}")]
    Iceoryx { what: &'static str, detail: String },
    /// No shared memory could be set aside for a message of `len` bytes: that message is lost,
    /// the publisher still works for smaller ones.
    #[error("iceoryx2 loan of {len} bytes: {detail}")]
    Loan { len: usize, detail: String },
    #[error("{path} belongs to uid {uid}, not to you: another user runs this run id or planted the file; choose another run id, or have it removed")]
    ForeignFile { path: String, uid: u32 },
}

/// Chunks a trajectory subscriber (the learner, an actor host's bridge) holds before a publisher
/// waits. Deep enough that a bridge gathering small chunks into one network message for 100 µs
/// does not stall the actors; the credits, not this buffer, bound the chunks in flight.
pub const TRAJ_BUFFER: usize = 64;
/// Trajectory subscribers at once: the learner, the replay server (DQN's transitions) or a
/// bridge, and one more while a restarted one's dead port is cleaned up. Every publisher's shared
/// memory holds `subscribers × (buffer + borrowed)` chunks, so this is kept small.
const TRAJ_SUBSCRIBERS: usize = 4;
/// Episodes the replay server's subscriber holds before a publisher waits.
pub const EPISODE_BUFFER: usize = 64;

/// How a lossless publisher waits while a subscriber's buffer is full: a few quick retries, then
/// a short sleep between tries. (iceoryx2's own wait yields 10 000 times before it sleeps, which
/// on a two-core host takes the CPU that the full subscriber — a bridge, the learner — needs to
/// drain its buffer.)
fn wait_for_room(info: &iceoryx2::port::BackpressureInfo) -> iceoryx2::port::BackpressureAction {
    if info.retries >= 32 {
        let pause = if info.elapsed_time < Duration::from_millis(1) { 20 } else { 200 };
        std::thread::sleep(Duration::from_micros(pause));
    }
    iceoryx2::port::BackpressureAction::Retry
}

fn ice<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> BusError {
    move |e| BusError::Iceoryx { what, detail: format!("{e:?}") }
}

/// Topics and their service names.
pub mod topic {
    pub const TRAJ: &str = "opr/traj";
    pub const EPISODES: &str = "opr/episodes";
    pub const PARAMS: &str = "opr/params";
    pub const CONTROL: &str = "opr/control";
    pub const STATUS: &str = "opr/status";
    pub const CREDITS: &str = "opr/credits";
    pub const SAMPLE: &str = "opr/sample";
    pub const STATS: &str = "opr/stats";
    /// Events: who is woken.
    pub const WAKE_LEARNER: &str = "opr/wake/learner";
    pub const WAKE_REPLAY: &str = "opr/wake/replay";
    pub const WAKE_ACTORS: &str = "opr/wake/actors";
    /// An actor's gymnasium worker (`python/opr_gym`): requests, and the events waking each side.
    pub const GYM: &str = "opr/gym";
    pub const GYM_WAKE_WORKER: &str = "opr/gym/wake-worker";
    pub const GYM_WAKE_ACTOR: &str = "opr/gym/wake-actor";
    /// The replay server notifies after answering requests, so clients block instead of polling.
    pub const WAKE_CLIENTS: &str = "opr/wake/clients";
    /// Benchmarks' own topics (same QoS as `traj`).
    pub const BENCH: &str = "opr/bench/traj";
    pub const BENCH_ACK: &str = "opr/bench/ack";
}

/// The iceoryx2 prefix of a run: every file of the run starts with it.
pub fn run_prefix(run_id: &str) -> String {
    format!("opr_{run_id}_")
}

/// One process's connection to a run's shared memory.
pub struct Bus {
    node: Node<Ipc>,
    config: Config,
}

impl Bus {
    /// Creates this process's node in the run's namespace. Signal handling stays with the process
    /// (iceoryx2's own is disabled) so every binary handles Ctrl-C and SIGTERM the same way.
    pub fn open(run_id: &str, node_name: &str) -> Result<Self, BusError> {
        let config = run_config(run_id)?;
        refuse_foreign_files(run_id)?;
        let name = NodeName::new(node_name).map_err(ice("node name"))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(ice("node create"))?;
        restrict_run_files(run_id);
        Ok(Self { node, config })
    }

    pub fn node(&self) -> &Node<Ipc> {
        &self.node
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    fn name(s: &str) -> Result<ServiceName, BusError> {
        ServiceName::new(s).map_err(ice("service name"))
    }

    /// A lossless byte topic (trajectories, episodes, benchmarks): a full subscriber buffer makes the
    /// publisher wait rather than drop.
    fn lossless_bytes(&self, topic: &str, buffer: usize, subscribers: usize) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], ()>, BusError> {
        self.node
            .service_builder(&Self::name(topic)?)
            .publish_subscribe::<[u8]>()
            .payload_alignment(Alignment::new(8).expect("8 is a power of two"))
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(buffer)
            .subscriber_max_borrowed_samples(4)
            .history_size(0)
            .max_publishers(MAX_PORTS)
            .max_subscribers(subscribers)
            .max_nodes(MAX_PORTS)
            .open_or_create()
            .map_err(ice("open byte topic"))
    }

    /// History-1 byte topic (parameters): a late subscriber gets the latest; old ones are overwritten.
    fn latest_bytes(&self, topic: &str) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], ()>, BusError> {
        self.node
            .service_builder(&Self::name(topic)?)
            .publish_subscribe::<[u8]>()
            .payload_alignment(Alignment::new(8).expect("8 is a power of two"))
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(1)
            .history_size(1)
            .max_publishers(4)
            .max_subscribers(MAX_PORTS)
            .max_nodes(MAX_PORTS)
            .open_or_create()
            .map_err(ice("open latest topic"))
    }

    fn bytes_publisher(
        factory: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], ()>,
        initial_len: usize,
    ) -> Result<BytesPublisher, BusError> {
        factory
            .publisher_builder()
            .initial_max_slice_len(initial_len.max(64))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(wait_for_room)
            .max_loaned_samples(2)
            .create()
            .map_err(ice("create publisher"))
    }

    pub fn traj_publisher(&self, initial_len: usize) -> Result<BytesPublisher, BusError> {
        Self::bytes_publisher(self.lossless_bytes(topic::TRAJ, TRAJ_BUFFER, TRAJ_SUBSCRIBERS)?, initial_len)
    }
    pub fn traj_subscriber(&self) -> Result<BytesSubscriber, BusError> {
        self.lossless_bytes(topic::TRAJ, TRAJ_BUFFER, TRAJ_SUBSCRIBERS)?.subscriber_builder().buffer_size(TRAJ_BUFFER).create().map_err(ice("create subscriber"))
    }
    pub fn episode_publisher(&self, initial_len: usize) -> Result<BytesPublisher, BusError> {
        Self::bytes_publisher(self.lossless_bytes(topic::EPISODES, EPISODE_BUFFER, 8)?, initial_len)
    }
    pub fn episode_subscriber(&self) -> Result<BytesSubscriber, BusError> {
        self.lossless_bytes(topic::EPISODES, EPISODE_BUFFER, 8)?.subscriber_builder().buffer_size(EPISODE_BUFFER).create().map_err(ice("create subscriber"))
    }
    pub fn bench_publisher(&self, topic: &str, initial_len: usize) -> Result<BytesPublisher, BusError> {
        Self::bytes_publisher(self.lossless_bytes(topic, 16, 8)?, initial_len)
    }
    pub fn bench_subscriber(&self, topic: &str) -> Result<BytesSubscriber, BusError> {
        self.lossless_bytes(topic, 16, 8)?.subscriber_builder().buffer_size(16).create().map_err(ice("create subscriber"))
    }
    pub fn params_publisher(&self, initial_len: usize) -> Result<BytesPublisher, BusError> {
        Self::bytes_publisher(self.latest_bytes(topic::PARAMS)?, initial_len)
    }
    pub fn params_subscriber(&self) -> Result<BytesSubscriber, BusError> {
        self.latest_bytes(topic::PARAMS)?.subscriber_builder().buffer_size(1).history_request(1).create().map_err(ice("create subscriber"))
    }

    fn latest_typed<T: core::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        topic: &str,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>, BusError> {
        self.node
            .service_builder(&Self::name(topic)?)
            .publish_subscribe::<T>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(1)
            .history_size(1)
            .max_publishers(MAX_PORTS)
            .max_subscribers(MAX_PORTS)
            .max_nodes(MAX_PORTS)
            .open_or_create()
            .map_err(ice("open typed topic"))
    }

    pub fn control_publisher(&self) -> Result<Publisher<Ipc, Control, ()>, BusError> {
        self.latest_typed::<Control>(topic::CONTROL)?.publisher_builder().create().map_err(ice("create publisher"))
    }
    pub fn control_subscriber(&self) -> Result<Subscriber<Ipc, Control, ()>, BusError> {
        self.latest_typed::<Control>(topic::CONTROL)?.subscriber_builder().buffer_size(1).history_request(1).create().map_err(ice("create subscriber"))
    }
    pub fn credits_publisher(&self) -> Result<Publisher<Ipc, Credits, ()>, BusError> {
        self.latest_typed::<Credits>(topic::CREDITS)?.publisher_builder().create().map_err(ice("create publisher"))
    }
    pub fn credits_subscriber(&self) -> Result<Subscriber<Ipc, Credits, ()>, BusError> {
        self.latest_typed::<Credits>(topic::CREDITS)?.subscriber_builder().buffer_size(1).history_request(1).create().map_err(ice("create subscriber"))
    }
    /// Status is a heartbeat from every process: a buffer of one would let two processes that
    /// publish between two reads hide each other, so it holds [`STATUS_BUFFER`].
    fn status_service(&self) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, ProcessStatus, ()>, BusError> {
        self.node
            .service_builder(&Self::name(topic::STATUS)?)
            .publish_subscribe::<ProcessStatus>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(STATUS_BUFFER)
            .history_size(1)
            .max_publishers(MAX_PORTS)
            .max_subscribers(MAX_PORTS)
            .max_nodes(MAX_PORTS)
            .open_or_create()
            .map_err(ice("open status topic"))
    }
    pub fn status_publisher(&self) -> Result<Publisher<Ipc, ProcessStatus, ()>, BusError> {
        self.status_service()?.publisher_builder().create().map_err(ice("create publisher"))
    }
    pub fn status_subscriber(&self) -> Result<Subscriber<Ipc, ProcessStatus, ()>, BusError> {
        self.status_service()?.subscriber_builder().buffer_size(STATUS_BUFFER).history_request(1).create().map_err(ice("create subscriber"))
    }

    fn sample_service(&self) -> Result<iceoryx2::service::port_factory::request_response::PortFactory<Ipc, SampleRequest, (), [u8], ()>, BusError> {
        self.node
            .service_builder(&Self::name(topic::SAMPLE)?)
            .request_response::<SampleRequest, [u8]>()
            .response_payload_alignment(Alignment::new(8).expect("8 is a power of two"))
            .enable_safe_overflow_for_requests(false)
            .enable_safe_overflow_for_responses(false)
            .max_active_requests_per_client(4)
            .max_response_buffer_size(4)
            .max_servers(2)
            .max_clients(64)
            .max_nodes(MAX_PORTS)
            .open_or_create()
            .map_err(ice("open sample service"))
    }

    pub fn sample_client(&self) -> Result<SampleClient, BusError> {
        self.sample_service()?.client_builder().create().map_err(ice("create sample client"))
    }
    pub fn sample_server(&self) -> Result<SampleServer, BusError> {
        self.sample_service()?
            .server_builder()
            .initial_max_slice_len(64 * 1024)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ice("create sample server"))
    }

    /// The stats service; `create`: make it if it does not exist yet (else only open it).
    fn stats_service(&self, create: bool) -> Result<iceoryx2::service::port_factory::request_response::PortFactory<Ipc, StatsRequest, (), StatsReply, ()>, BusError> {
        let builder = self
            .node
            .service_builder(&Self::name(topic::STATS)?)
            .request_response::<StatsRequest, StatsReply>()
            .max_active_requests_per_client(2)
            .max_servers(2)
            .max_clients(64)
            .max_nodes(MAX_PORTS);
        if create {
            builder.open_or_create().map_err(ice("open stats service"))
        } else {
            builder.open().map_err(ice("open stats service"))
        }
    }
    pub fn stats_client(&self) -> Result<StatsClient, BusError> {
        self.stats_service(true)?.client_builder().create().map_err(ice("create stats client"))
    }
    /// A stats client and the replay server's wake-up, only if a replay server made them: a caller
    /// outside the run (`opr stats`) creates nothing in shared memory, so it leaves nothing behind
    /// and never has to remove files a run that is just starting might be creating.
    pub fn existing_stats_client(&self) -> Result<(StatsClient, Notifier<Ipc>), BusError> {
        let (service, wake) = (self.stats_service(false)?, self.event(topic::WAKE_REPLAY, false)?);
        let client = service.client_builder().create().map_err(ice("create stats client"))?;
        Ok((client, wake.notifier_builder().create().map_err(ice("create notifier"))?))
    }
    pub fn stats_server(&self) -> Result<StatsServer, BusError> {
        self.stats_service(true)?.server_builder().create().map_err(ice("create stats server"))
    }

    /// An event service; `create`: make it if it does not exist yet (else only open it).
    fn event(&self, topic: &str, create: bool) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, BusError> {
        let builder = self.node.service_builder(&Self::name(topic)?).event().max_notifiers(MAX_PORTS).max_listeners(MAX_PORTS).max_nodes(MAX_PORTS);
        if create {
            builder.open_or_create().map_err(ice("open event"))
        } else {
            builder.open().map_err(ice("open event"))
        }
    }
    pub fn notifier(&self, topic: &str) -> Result<Notifier<Ipc>, BusError> {
        self.event(topic, true)?.notifier_builder().create().map_err(ice("create notifier"))
    }
    pub fn listener(&self, topic: &str) -> Result<Listener<Ipc>, BusError> {
        self.event(topic, true)?.listener_builder().create().map_err(ice("create listener"))
    }

    /// The request-response service between an actor and its gymnasium worker ([`crate::gym`]),
    /// and the events that wake each side. iceoryx2's default limits, which the worker (Python,
    /// opening with the same defaults) can meet; the actor creates them before it starts the worker.
    pub fn gym_client(&self) -> Result<(GymClient, Notifier<Ipc>, Listener<Ipc>), BusError> {
        let align = Alignment::new(8).expect("8 is a power of two");
        let client = self
            .node
            .service_builder(&Self::name(topic::GYM)?)
            .request_response::<[u8], [u8]>()
            .request_payload_alignment(align)
            .response_payload_alignment(align)
            .open_or_create()
            .map_err(ice("open gym service"))?
            .client_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ice("create gym client"))?;
        let event = |name: &str| self.node.service_builder(&Self::name(name)?).event().open_or_create().map_err(ice("open gym event"));
        let wake_worker = event(topic::GYM_WAKE_WORKER)?.notifier_builder().create().map_err(ice("create notifier"))?;
        let wake_actor = event(topic::GYM_WAKE_ACTOR)?.listener_builder().create().map_err(ice("create listener"))?;
        Ok((client, wake_worker, wake_actor))
    }

    /// Removes resources of dead nodes of this run (a killed process's ports and segments).
    pub fn cleanup_dead_nodes(&self) -> usize {
        let state = self.node.try_cleanup_dead_nodes();
        state.cleanups as usize
    }
}

/// Loans `len` bytes from `publisher`, lets `fill` write every one of them in place, and sends.
/// An error from `fill` drops the loan unsent and is returned inside `Ok`.
pub fn send_in_place<E>(publisher: &BytesPublisher, len: usize, fill: impl FnOnce(&mut [u8]) -> Result<(), E>) -> Result<Result<(), E>, BusError> {
    let mut sample = publisher.loan_slice_uninit(len).map_err(|e| BusError::Loan { len, detail: format!("{e:?}") })?;
    // SAFETY: u8 has no invalid values, and `fill` writes every byte (the layouts' writers zero
    // their headers and padding) before the sample is sent.
    let buf = unsafe { &mut *(sample.payload_mut() as *mut [core::mem::MaybeUninit<u8>] as *mut [u8]) };
    if let Err(e) = fill(buf) {
        return Ok(Err(e));
    }
    unsafe { sample.assume_init() }.send().map_err(ice("send"))?;
    Ok(Ok(()))
}

/// Waits on a listener for up to `timeout`, taking every pending event. Returns whether any arrived.
pub fn wait_for(listener: &Listener<Ipc>, timeout: Duration) -> bool {
    listener.timed_wait(|_| {}, timeout).is_ok_and(|n| n > 0)
}

/// The iceoryx2 config of a run: every file under the run's prefix.
fn run_config(run_id: &str) -> Result<Config, BusError> {
    if run_id.is_empty() || !run_id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') || run_id.len() > 64 {
        return Err(BusError::BadRunId(run_id.to_string()));
    }
    // iceoryx2 warns on stderr about resources another process already cleaned up; keep its
    // log to errors unless IOX2_LOG_LEVEL says otherwise.
    set_log_level_from_env_or(LogLevel::Error);
    let mut config = Config::default();
    config.global.prefix = FileName::new(run_prefix(run_id).as_bytes()).map_err(|_| BusError::BadRunId(run_id.to_string()))?;
    Ok(config)
}

/// A live process of a run, as iceoryx2's node registry knows it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LiveNode {
    pub name: String,
    pub pid: u32,
}

impl std::fmt::Display for LiveNode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} (pid {})", self.name, self.pid)
    }
}

/// The run's nodes whose processes are alive, this process's own excluded.
pub fn live_nodes(run_id: &str) -> Result<Vec<LiveNode>, BusError> {
    let config = run_config(run_id)?;
    let own = std::process::id();
    let mut out = Vec::new();
    Node::<Ipc>::list(&config, |state| {
        if let NodeState::Alive(view) = state {
            if let Some(d) = view.details() {
                let pid = d.process_id().value() as u32;
                if pid != own {
                    out.push(LiveNode { name: d.name().to_string(), pid });
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(ice("list nodes"))?;
    Ok(out)
}

/// Removes what a process left in shared memory once no process of the run is alive any more (a
/// standalone `opr replay` or `opr stats` that was the run's only process).
pub fn remove_run_files_if_unused(run_id: &str) -> usize {
    match live_nodes(run_id) {
        // A run being started holds its locks before its processes have nodes: an `opr stats` in
        // that moment must not delete what they are creating.
        Ok(live) if live.is_empty() && !crate::run_lock::run_is_claimed(run_id) => remove_run_files(run_id),
        _ => 0,
    }
}

/// The run's shared-memory files in `dir` that are regular files of this user, never through a
/// link: another user may plant `opr_<run>_x -> /some/file` in the world-writable /dev/shm.
fn own_run_files(dir: &std::path::Path, prefix: &str) -> Vec<std::path::PathBuf> {
    use std::os::unix::fs::MetadataExt;
    let uid = unsafe { libc::geteuid() };
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    entries
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        // DirEntry::metadata does not follow links. iceoryx2's event sockets are files of ours too.
        .filter(|e| e.metadata().is_ok_and(|m| (m.file_type().is_file() || std::os::unix::fs::FileTypeExt::is_socket(&m.file_type())) && m.uid() == uid))
        .map(|e| e.path())
        .collect()
}

/// A file of the run's prefix in /dev/shm that another user owns would be used (or make iceoryx2
/// fail obscurely): refuse the run instead, naming it.
fn refuse_foreign_files(run_id: &str) -> Result<(), BusError> {
    use std::os::unix::fs::MetadataExt;
    let prefix = run_prefix(run_id);
    let uid = unsafe { libc::geteuid() };
    let Ok(entries) = std::fs::read_dir("/dev/shm") else { return Ok(()) };
    for e in entries.flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&prefix)) {
        if let Ok(m) = e.metadata() {
            if m.uid() != uid {
                return Err(BusError::ForeignFile { path: e.path().display().to_string(), uid: m.uid() });
            }
        }
    }
    Ok(())
}

/// Makes every shared-memory file of the run readable and writable by its owner only. iceoryx2
/// creates its data segments so already; its global management segment it creates world-writable.
/// The file is opened without following links and changed through that descriptor, so a link
/// swapped in after the listing is never followed either.
pub fn restrict_run_files(run_id: &str) {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt, PermissionsExt};
    let uid = unsafe { libc::geteuid() };
    for path in own_run_files(std::path::Path::new("/dev/shm"), &run_prefix(run_id)) {
        let Ok(file) = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK).open(&path) else { continue };
        let Ok(meta) = file.metadata() else { continue };
        let mode = meta.permissions().mode();
        if meta.file_type().is_file() && meta.uid() == uid && mode & 0o077 != 0 {
            let _ = file.set_permissions(std::fs::Permissions::from_mode(mode & 0o700));
        }
    }
}

/// Deletes every file a run left in shared memory and in iceoryx2's directory (regular files of
/// this user only; links are not followed, neither as files nor as folders). Call only when no
/// process of the run is alive. Returns how many files were removed.
pub fn remove_run_files(run_id: &str) -> usize {
    let prefix = run_prefix(run_id);
    let mut removed = 0;
    let mut stack = vec![std::path::PathBuf::from("/dev/shm"), std::path::PathBuf::from("/tmp/iceoryx2")];
    while let Some(dir) = stack.pop() {
        if let Ok(entries) = std::fs::read_dir(&dir) {
            stack.extend(entries.flatten().filter(|e| e.file_type().is_ok_and(|t| t.is_dir())).map(|e| e.path()));
        }
        removed += own_run_files(&dir, &prefix).iter().filter(|p| std::fs::remove_file(p).is_ok()).count();
    }
    removed
}
