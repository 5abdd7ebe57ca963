//! The world trait every simulator implements. Worlds know nothing of transport or networks.

use opr_proto::traj::ObsDtype;
pub use opr_proto::ObsSpec;

/// What a world's observations and actions look like (read through as its [`ObsSpec`]), and its
/// episode limit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorldSpec {
    pub obs: ObsSpec,
    /// Steps after which an episode is cut (truncated, not terminal).
    pub max_steps: usize,
}

impl std::ops::Deref for WorldSpec {
    type Target = ObsSpec;
    fn deref(&self) -> &ObsSpec {
        &self.obs
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOutcome {
    pub reward: f32,
    /// The episode ended by the world's rules (failure or success).
    pub terminal: bool,
    /// The episode was cut by the step limit.
    pub truncated: bool,
}

impl StepOutcome {
    pub fn ended(&self) -> bool {
        self.terminal || self.truncated
    }
}

/// Episode facts for metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeInfo {
    pub success: bool,
    /// Metres for navigation worlds, steps for cartpole.
    pub path_length: f32,
    /// Shortest path from the start to success, where the world knows it (for SPL).
    pub shortest_path: Option<f32>,
    /// Steps of the shortest successful episode from the start (Done included), where the world
    /// knows it (HiNL reports the episodes of at least 5).
    pub shortest_steps: Option<u32>,
    /// Where the episode ended, where the world knows: the distance to its goal, and the speed
    /// its last step moved at (pointgoal: metres, m/s; at a crash, the impact speed).
    pub end_distance: Option<f32>,
    pub end_speed: Option<f32>,
}

/// A seeded simulator stepped one action at a time. Implementations are deterministic: the same
/// `reset` seed and actions give the same episode.
pub trait World: Send {
    fn spec(&self) -> WorldSpec;
    /// Starts a new episode for `target`.
    fn reset(&mut self, seed: u64, target: u32);
    /// Applies `action` (< `spec().num_actions`; others are treated as action 0).
    fn step(&mut self, action: u8) -> StepOutcome;
    /// Writes the current observation, `spec().obs_bytes()` bytes in the wire dtype.
    fn observe(&self, out: &mut [u8]);
    fn episode_info(&self) -> EpisodeInfo;
    /// Sets the step limit of the following episodes (evaluation runs longer ones); worlds with
    /// a fixed limit ignore it.
    fn set_episode_limit(&mut self, _steps: usize) {}
    /// Where the agent is, as a discrete place (objnav: its grid cell), for counting first visits
    /// within an episode ([`opr_proto::traj::FLAG_NEW_PLACE`]); None where the world has no such notion.
    fn place(&self) -> Option<u64> {
        None
    }
}

/// A world could not be stepped (a gymnasium worker failed or went away).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct WorldError(pub String);

/// The worlds of one process's agents, stepped together: a world in another process (a gymnasium
/// worker, [`crate::gym`]) steps all of them in one round trip. Agents are indexed 0..len.
pub trait Worlds {
    fn spec(&self) -> WorldSpec;
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Starts agent `a`'s next episode for `target`.
    fn reset(&mut self, a: usize, seed: u64, target: u32) -> Result<(), WorldError>;
    /// Steps every agent with its action. `reset_seeds[a]` is the seed agent `a`'s next episode
    /// starts with if this one ends now (a batched world resets it at once; [`Worlds::reset`]
    /// with that seed then costs nothing).
    fn step_all(&mut self, actions: &[u8], reset_seeds: &[u64], out: &mut [StepOutcome]) -> Result<(), WorldError>;
    /// [`Worlds::step_all`] where only the `active` agents' outcomes matter: worlds of this
    /// process leave the others unstepped (a batched world steps them all anyway).
    fn step_active(&mut self, actions: &[u8], reset_seeds: &[u64], active: &[bool], out: &mut [StepOutcome]) -> Result<(), WorldError> {
        let _ = active;
        self.step_all(actions, reset_seeds, out)
    }
    /// Agent `a`'s current observation (where its last step ended, until it is reset).
    fn observe(&self, a: usize, out: &mut [u8]);
    fn episode_info(&self, a: usize) -> EpisodeInfo;
    fn set_episode_limit(&mut self, steps: usize);
    /// Agent `a`'s place ([`World::place`]); None where the worlds have none.
    fn place(&self, a: usize) -> Option<u64> {
        let _ = a;
        None
    }
}

/// Worlds of this process, stepped one after another.
impl Worlds for Vec<Box<dyn World>> {
    fn spec(&self) -> WorldSpec {
        self[0].spec()
    }
    fn len(&self) -> usize {
        <[Box<dyn World>]>::len(self)
    }
    fn reset(&mut self, a: usize, seed: u64, target: u32) -> Result<(), WorldError> {
        self[a].reset(seed, target);
        Ok(())
    }
    fn step_all(&mut self, actions: &[u8], _reset_seeds: &[u64], out: &mut [StepOutcome]) -> Result<(), WorldError> {
        for ((w, &a), o) in self.iter_mut().zip(actions).zip(out) {
            *o = w.step(a);
        }
        Ok(())
    }
    fn step_active(&mut self, actions: &[u8], _reset_seeds: &[u64], active: &[bool], out: &mut [StepOutcome]) -> Result<(), WorldError> {
        for (((w, &a), &on), o) in self.iter_mut().zip(actions).zip(active).zip(out) {
            *o = if on { w.step(a) } else { StepOutcome::default() };
        }
        Ok(())
    }
    fn observe(&self, a: usize, out: &mut [u8]) {
        self[a].observe(out)
    }
    fn episode_info(&self, a: usize) -> EpisodeInfo {
        self[a].episode_info()
    }
    fn set_episode_limit(&mut self, steps: usize) {
        self.iter_mut().for_each(|w| w.set_episode_limit(steps));
    }
    fn place(&self, a: usize) -> Option<u64> {
        self[a].place()
    }
}

/// Decodes one wire observation to the network's f32 input (u8 → [0, 1]).
pub fn decode_obs(dtype: ObsDtype, bytes: &[u8], out: &mut [f32]) {
    match dtype {
        ObsDtype::F32 => out.copy_from_slice(bytemuck::cast_slice(bytes)),
        ObsDtype::U8 => {
            for (o, &b) in out.iter_mut().zip(bytes) {
                *o = b as f32 / 255.0;
            }
        }
    }
}

/// A world as a run config names it, parsed once: `cartpole`, `pointgoal` (then optionally
/// `:shaping=<scale>`, the factor on eq. 5, `:progress=<reward per metre of approach>`, and the
/// collision lattice's `:points=<per ring>`, `:rings=<count>`, `:spacing=<the first ring's radius and the step between rings, m>`),
/// `objnav`, `objnav:<scene>` or
/// `objnav:<first>-<last>` (scenes first..=last, one drawn per episode), then any of `:random`
/// (objects re-placed every episode), `:anytarget` (a target drawn per episode, named in the
/// observation), `:reach=<metres>` (the success distance; 1.5 is HiNL's), `:wrongdone=<cost>`
/// (what an unsuccessful Done costs besides its step, 0..=5), `:progress=<reward>` (paid per
/// action of approach to the target, 0..=1) and `:donenovelty=<bonus>` (paid for an unsuccessful
/// Done in a cell where the agent has not tried one for its target, 0..=5).
/// Its spec is known without building it; a world is built only to be stepped.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum WorldName {
    CartPole,
    PointGoal(crate::pointgoal::PointGoalParams),
    ObjNav(crate::objnav::ObjNavParams),
    /// A gymnasium environment, stepped by a Python worker ([`crate::gym`]).
    Gym(crate::gym::GymParams),
    /// The memory task [`crate::recall`]: the cue, then this many steps before "go".
    Recall(u32),
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UnknownWorld {
    #[error("unknown world {0:?} (available: cartpole, pointgoal[:shaping=<0..1>][:progress=<0..100>][:points=<1..64>][:rings=<1..8>][:spacing=<0.05..2 m>][:crash=<0..1000>][:reward=<scale>][:normalised], objnav, objnav:<scene>|<first>-<last>[:random][:anytarget][:reach=<0.25..5 m>][:wrongdone=<0..5>][:progress=<0..1>][:donenovelty=<0..5>], recall[:<delay 1..1000>], gym:<gymnasium id>)")]
    Name(String),
    #[error("{0}")]
    Gym(String),
}

impl std::str::FromStr for WorldName {
    type Err = UnknownWorld;

    fn from_str(name: &str) -> Result<Self, UnknownWorld> {
        if let Some(gym) = name.strip_prefix("gym:") {
            return crate::gym::GymParams::parse(gym).map(Self::Gym).map_err(UnknownWorld::Gym);
        }
        match name {
            "cartpole" => Ok(Self::CartPole),
            "recall" => Ok(Self::Recall(crate::recall::DEFAULT_DELAY)),
            other if other.starts_with("recall:") => match other["recall:".len()..].parse::<u32>() {
                Ok(d) if (1..=crate::recall::MAX_DELAY).contains(&d) => Ok(Self::Recall(d)),
                _ => Err(UnknownWorld::Name(other.to_string())),
            },
            other => pointgoal_params(other)
                .map(Self::PointGoal)
                .or_else(|| objnav_params(other).map(Self::ObjNav))
                .ok_or_else(|| UnknownWorld::Name(other.to_string())),
        }
    }
}

impl TryFrom<String> for WorldName {
    type Error = UnknownWorld;
    fn try_from(name: String) -> Result<Self, UnknownWorld> {
        name.parse()
    }
}

impl From<WorldName> for String {
    fn from(w: WorldName) -> String {
        w.to_string()
    }
}

impl std::fmt::Display for WorldName {
    /// The name it was parsed from, in its canonical spelling.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::CartPole => write!(f, "cartpole"),
            Self::PointGoal(p) => {
                write!(f, "pointgoal")?;
                let d = crate::pointgoal::PointGoalParams::default();
                if p.shaping_scale != d.shaping_scale {
                    write!(f, ":shaping={}", p.shaping_scale)?;
                }
                if p.progress_scale != d.progress_scale {
                    write!(f, ":progress={}", p.progress_scale)?;
                }
                if p.lattice_points != d.lattice_points {
                    write!(f, ":points={}", p.lattice_points)?;
                }
                if p.lattice_rings != d.lattice_rings {
                    write!(f, ":rings={}", p.lattice_rings)?;
                }
                if p.lattice_spacing != d.lattice_spacing {
                    write!(f, ":spacing={}", p.lattice_spacing)?;
                }
                if p.crash_penalty != d.crash_penalty {
                    write!(f, ":crash={}", p.crash_penalty)?;
                }
                if p.reward_scale != d.reward_scale {
                    write!(f, ":reward={}", p.reward_scale)?;
                }
                if p.normalised_obs {
                    write!(f, ":normalised")?;
                }
                Ok(())
            }
            Self::ObjNav(p) => {
                write!(f, "objnav:{}", p.scene)?;
                if p.scenes > 1 {
                    write!(f, "-{}", p.scene + p.scenes - 1)?;
                }
                if p.randomize_objects {
                    write!(f, ":random")?;
                }
                if p.random_target {
                    write!(f, ":anytarget")?;
                }
                if p.success_distance != crate::objnav::ObjNavParams::default().success_distance {
                    write!(f, ":reach={}", p.success_distance)?;
                }
                if p.wrong_done_cost != 0.0 {
                    write!(f, ":wrongdone={}", p.wrong_done_cost)?;
                }
                if p.progress_reward != 0.0 {
                    write!(f, ":progress={}", p.progress_reward)?;
                }
                if p.done_novelty != 0.0 {
                    write!(f, ":donenovelty={}", p.done_novelty)?;
                }
                Ok(())
            }
            Self::Gym(p) => write!(f, "gym:{p}"),
            Self::Recall(d) if *d == crate::recall::DEFAULT_DELAY => write!(f, "recall"),
            Self::Recall(d) => write!(f, "recall:{d}"),
        }
    }
}

impl WorldName {
    /// The name with only letters, digits and '-' (for run ids and file names).
    pub fn slug(&self) -> String {
        self.to_string().replace(|c: char| !c.is_ascii_alphanumeric(), "-")
    }

    /// What its observations and actions look like, without building it.
    pub fn spec(&self) -> WorldSpec {
        match self {
            Self::CartPole => crate::cartpole::CartPole::SPEC,
            Self::PointGoal(p) => p.spec(),
            Self::ObjNav(p) => p.spec(),
            Self::Gym(p) => p.spec(),
            Self::Recall(d) => crate::recall::Recall::spec(*d),
        }
    }

    /// One world of this process, to be stepped (not a gymnasium world: those live in a worker,
    /// see [`WorldName::open`]).
    pub fn build(&self) -> Result<Box<dyn World>, WorldError> {
        Ok(match self {
            Self::CartPole => Box::new(crate::cartpole::CartPole::new()),
            Self::PointGoal(p) => Box::new(crate::pointgoal::PointGoal::new(*p)),
            Self::ObjNav(p) => Box::new(crate::objnav::ObjNav::new(*p)),
            Self::Recall(d) => Box::new(crate::recall::Recall::new(*d)),
            Self::Gym(p) => return Err(WorldError(format!("gym:{}: a gymnasium world steps in a Python worker; this tool takes only the built-in worlds", p.id()))),
        })
    }

    /// `n` worlds of this process for the agents of one process (see [`WorldName::build`]).
    /// Worlds with a fixed layout share one scene, so each camera view is ray cast once per
    /// process rather than once per agent.
    pub fn build_many(&self, n: usize) -> Result<Vec<Box<dyn World>>, WorldError> {
        match self {
            Self::ObjNav(p) if !p.randomize_objects => {
                let scenes = p.fixed_scenes();
                Ok((0..n).map(|_| Box::new(crate::objnav::ObjNav::with_scenes(*p, scenes.clone())) as Box<dyn World>).collect())
            }
            _ => (0..n).map(|_| self.build()).collect(),
        }
    }

    /// The worlds of `n` agents, ready to step: built here, or a gymnasium worker started for them.
    pub fn open(&self, n: usize) -> Result<Box<dyn Worlds>, WorldError> {
        match self {
            Self::Gym(p) => Ok(Box::new(crate::gym::GymWorlds::start(*p, n)?)),
            _ => Ok(Box::new(self.build_many(n)?)),
        }
    }
}

fn pointgoal_params(name: &str) -> Option<crate::pointgoal::PointGoalParams> {
    let mut parts = name.split(':');
    if parts.next()? != "pointgoal" {
        return None;
    }
    let mut p = crate::pointgoal::PointGoalParams::default();
    for part in parts {
        match part.split_once('=') {
            Some(("shaping", x)) => p.shaping_scale = x.parse().ok().filter(|s: &f32| (0.0..=1.0).contains(s))?,
            Some(("progress", x)) => p.progress_scale = x.parse().ok().filter(|s: &f32| (0.0..=100.0).contains(s))?,
            Some(("points", x)) => p.lattice_points = x.parse().ok().filter(|n| (1..=64).contains(n))?,
            Some(("rings", x)) => p.lattice_rings = x.parse().ok().filter(|n| (1..=8).contains(n))?,
            Some(("spacing", x)) => p.lattice_spacing = x.parse().ok().filter(|s: &f32| (0.05..=2.0).contains(s))?,
            Some(("crash", x)) => p.crash_penalty = x.parse().ok().filter(|c: &f32| (0.0..=1000.0).contains(c))?,
            Some(("reward", x)) => p.reward_scale = x.parse().ok().filter(|s: &f32| *s > 0.0 && *s <= 100.0)?,
            None if part == "normalised" => p.normalised_obs = true,
            _ => return None,
        }
    }
    Some(p)
}

fn objnav_params(name: &str) -> Option<crate::objnav::ObjNavParams> {
    let mut parts = name.split(':');
    if parts.next()? != "objnav" {
        return None;
    }
    let mut p = crate::objnav::ObjNavParams::default();
    if let Some(scene) = parts.next() {
        match scene.split_once('-') {
            Some((first, last)) => {
                let (first, last): (u64, u64) = (first.parse().ok()?, last.parse().ok()?);
                p.scene = first;
                p.scenes = last.checked_sub(first).filter(|&d| d < crate::objnav::MAX_SCENES)? + 1;
            }
            None => p.scene = scene.parse().ok()?,
        }
    }
    for part in parts {
        match part.split_once('=') {
            None if part == "random" => p.randomize_objects = true,
            None if part == "anytarget" => p.random_target = true,
            Some(("reach", m)) => p.success_distance = m.parse().ok().filter(|d: &f32| (0.25..=5.0).contains(d))?,
            Some(("wrongdone", c)) => p.wrong_done_cost = c.parse().ok().filter(|c: &f32| (0.0..=5.0).contains(c))?,
            Some(("progress", k)) => p.progress_reward = k.parse().ok().filter(|k: &f32| (0.0..=1.0).contains(k))?,
            Some(("donenovelty", b)) => p.done_novelty = b.parse().ok().filter(|b: &f32| (0.0..=5.0).contains(b))?,
            _ => return None,
        }
    }
    Some(p)
}

/// Builds a built-in world by name (parses it; see [`WorldName`]).
pub fn make_world(name: &str) -> Result<Box<dyn World>, WorldError> {
    name.parse::<WorldName>().map_err(|e| WorldError(e.to_string()))?.build()
}

/// `n` built-in worlds by name (see [`WorldName::build_many`]).
pub fn make_worlds(name: &str, n: usize) -> Result<Vec<Box<dyn World>>, WorldError> {
    name.parse::<WorldName>().map_err(|e| WorldError(e.to_string()))?.build_many(n)
}

/// Mixes seeds (splitmix64), so per-agent and per-episode seeds are independent.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_world_name_round_trips_and_its_spec_is_the_built_worlds() {
        for name in ["cartpole", "recall", "recall:30", "pointgoal", "pointgoal:shaping=0.01", "pointgoal:shaping=1:progress=0", "pointgoal:points=16:rings=4:spacing=0.375", "pointgoal:reward=0.1:normalised", "pointgoal:crash=20", "objnav:0", "objnav:3:random", "objnav:1:reach=1.5", "objnav:2:random:reach=0.5", "objnav:0-19:random:anytarget:reach=1.5", "objnav:20-29:anytarget", "objnav:0:reach=1.5:wrongdone=1", "objnav:2:wrongdone=0.5", "objnav:0:progress=0.05", "objnav:0-19:anytarget:wrongdone=0.5:progress=0.1", "objnav:0:donenovelty=0.5"] {
            let w: WorldName = name.parse().unwrap();
            assert_eq!(w.to_string(), name);
            assert_eq!(w.to_string().parse::<WorldName>().unwrap(), w);
            assert_eq!(w.spec(), w.build().unwrap().spec(), "{name}");
            assert!(w.slug().bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-'), "{}", w.slug());
        }
        assert_eq!("objnav".parse::<WorldName>().unwrap().to_string(), "objnav:0");
        for bad in ["chess", "pointgoal:shaping=2", "pointgoal:fast", "pointgoal:points=0", "pointgoal:rings=9", "pointgoal:reward=0", "pointgoal:crash=-1", "pointgoal:normalised=1", "objnav:x", "objnav:5-2", "objnav:0-x", "objnav:0-99999", "objnav:0:reach=9", "objnav:0:wrongdone=6", "objnav:0:wrongdone=-1", "objnav:0:wrongdone", "objnav:0:progress=2", "objnav:0:progress=-0.1", "objnav:0:fast", ""] {
            let e = bad.parse::<WorldName>().unwrap_err();
            assert!(e.to_string().contains("unknown world") && e.to_string().contains("cartpole"), "{e}");
        }
    }
}
