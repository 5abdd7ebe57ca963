#!/usr/bin/env python3
"""Load the episodes a run's replay server stored into numpy, with the `mcap` package and its
protobuf decoder only (no OPR code).

The server logs every change to its store in `RUN_DIR/episodes/segment-NNNN.mcap`: targets on
`/replay/targets` (JSON), stored episodes on `/replay/episodes` (protobuf `opr.StoredEpisode`, its
schema inside the file; see replay/proto/opr/episode.proto) and evictions on `/replay/evictions`
(JSON). Replaying the segments in order (episodes minus evictions) gives the episodes the store
holds, as `opr episodes RUN_DIR --json --all` lists them for an undamaged log in the protobuf
format. (`opr episodes` also reads the first log format, recovers what follows a damaged chunk,
and shrinks a table a lost eviction left over its quota; this script notes those cases.)

    pip install -r examples/requirements.txt
    python examples/read_episodes.py runs/<id>            # a table per target
    python examples/read_episodes.py runs/<id> --json     # one JSON object
    python examples/read_episodes.py export.mcap          # an `opr episodes --export` file

In your own code:

    from read_episodes import load_episodes
    episodes = load_episodes("runs/<id>")
    ep = episodes[0]
    ep.observations   # (T + 1, obs_len), uint8 or float32; the last row is the final state
    ep.actions        # (T,) uint8;   ep.rewards (T,) float32;   ep.flags (T,) uint8
    ep.mu, ep.q       # (T, num_actions) float32: the behaviour policy and the actor's Q
    # (u8 observations are read-only views of the decoded bytes: np.array(...) to modify)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import NonSeekingReader
from mcap_protobuf.decoder import DecoderFactory

EPISODES, TARGETS, EVICTIONS = "/replay/episodes", "/replay/targets", "/replay/evictions"
OBS_DTYPE_U8 = 1
FLAG_DONE, FLAG_TRUNCATED, FLAG_SUCCESS = 1, 2, 4


@dataclasses.dataclass
class Episode:
    seq: int
    target: int
    actor_id: int
    agent_id: int
    policy_version: int
    episode_return: float
    path_length: float
    success: bool
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    flags: np.ndarray
    mu: np.ndarray
    q: np.ndarray
    episode_ids: np.ndarray

    @property
    def length(self) -> int:
        return len(self.actions)


def episode_from_message(m) -> Episode:
    """One decoded `opr.StoredEpisode` as numpy arrays."""
    steps, n = m.length, m.num_actions
    if m.obs_dtype == OBS_DTYPE_U8:
        obs = np.frombuffer(m.observations_u8, dtype=np.uint8)
    else:
        obs = np.asarray(m.observations_f32, dtype=np.float32)
    return Episode(
        seq=m.seq,
        target=m.target,
        actor_id=m.actor_id,
        agent_id=m.agent_id,
        policy_version=m.policy_version,
        episode_return=m.episode_return,
        path_length=m.path_length,
        success=m.success,
        observations=obs.reshape(steps + 1, m.obs_len),
        actions=np.asarray(m.actions, dtype=np.uint8),
        rewards=np.asarray(m.rewards, dtype=np.float32),
        flags=np.asarray(m.flags, dtype=np.uint8),
        mu=np.asarray(m.mu, dtype=np.float32).reshape(steps, n),
        q=np.asarray(m.q, dtype=np.float32).reshape(steps, n),
        episode_ids=np.asarray(m.episode_ids, dtype=np.uint32),
    )


def segments(where: Path) -> list[Path]:
    """The episode log's segments in the order the server wrote them: those of a run folder or of
    an episodes folder, or one .mcap file (an `opr episodes --export` file)."""
    if where.is_file():
        return [where]
    folder = where / "episodes" if (where / "episodes").is_dir() else where

    def number(p: Path) -> int:
        try:
            return int(p.stem.removeprefix("segment-"))
        except ValueError:
            return sys.maxsize
    return sorted(folder.glob("segment-*.mcap"), key=lambda p: (number(p), p.name))


@dataclasses.dataclass
class Log:
    """What replaying the log gives: the live episodes by seq, targets in order, and notes on
    anything that could not be read."""
    episodes: dict[int, Episode] = dataclasses.field(default_factory=dict)
    targets: list[int] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)


def read_log(run_dir: str | Path) -> Log:
    log = Log()
    files = segments(Path(run_dir))
    if not files:
        raise FileNotFoundError(f"{run_dir} is no .mcap file, and neither it nor its episodes/ holds a segment-*.mcap (was replay.persist off?)")
    for path in files:
        read, old_format, bad = 0, 0, 0
        # One decoder factory per file: it caches message types by schema id, which files share.
        decoders = DecoderFactory()
        with open(path, "rb") as f:
            try:
                # In file order: an eviction follows the episode it removes.
                for schema, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                    read += 1
                    if channel.topic == EPISODES and channel.message_encoding == "protobuf":
                        try:
                            ep = episode_from_message(decoders.decoder_for("protobuf", schema)(message.data))
                        except ValueError:  # arrays that do not fit the shape the record declares
                            bad += 1
                            continue
                        # A segment copied beside itself logs an episode twice: keep the first.
                        log.episodes.setdefault(ep.seq, ep)
                    elif channel.topic == EPISODES:
                        old_format += 1
                    elif channel.topic == TARGETS:
                        t = json.loads(message.data)["target"]
                        if t not in log.targets:
                            log.targets.append(t)
                    elif channel.topic == EVICTIONS:
                        log.episodes.pop(json.loads(message.data)["seq"], None)
            except Exception as e:  # a killed server's torn last chunk, or damage
                log.notes.append(f"{path.name}: reading stopped after {read} records: {type(e).__name__} {e} (opr episodes recovers what follows a damaged chunk)")
        if bad:
            log.notes.append(f"{path.name}: {bad} episode records whose arrays do not fit their shape, skipped")
        if old_format:
            log.notes.append(f"{path.name}: {old_format} episodes in the first log format (opr-traj-v1), skipped; `opr episodes RUN_DIR --export FILE.mcap` rewrites the run's episodes as protobuf, then read FILE.mcap")
    return log


def load_episodes(run_dir: str | Path) -> list[Episode]:
    """The run's stored episodes, by target and then seq."""
    return sorted(read_log(run_dir).episodes.values(), key=lambda e: (e.target, e.seq))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path, help="a run folder (holds episodes/), an episodes folder, or one .mcap file")
    ap.add_argument("--json", action="store_true", help="print one JSON object: every stored episode's fields and array shapes")
    args = ap.parse_args()
    try:
        log = read_log(args.run_dir)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    episodes = sorted(log.episodes.values(), key=lambda e: (e.target, e.seq))
    if args.json:
        rows = [
            {
                "seq": e.seq, "target": e.target, "return": e.episode_return, "length": e.length, "success": e.success,
                "reward_sum": float(e.rewards.sum(dtype=np.float64)),
                "observations_shape": list(e.observations.shape), "observations_dtype": str(e.observations.dtype),
                "mu_shape": list(e.mu.shape), "mu_row_sum_error": float(np.abs(e.mu.sum(axis=1) - 1).max()),
                "last_flags": int(e.flags[-1]),
            }
            for e in episodes
        ]
        print(json.dumps({"stored_total": len(episodes), "targets": log.targets, "notes": log.notes, "episodes": rows}))
        return 0
    for note in log.notes:
        print(f"note: {note}")
    print(f"{args.run_dir}: {len(episodes)} episodes stored, targets {log.targets}")
    print(f"{'target':>6} {'stored':>7} {'mean return':>12} {'mean length':>12} {'success':>8}")
    for t in sorted({e.target for e in episodes}):
        eps = [e for e in episodes if e.target == t]
        print(f"{t:>6} {len(eps):>7} {np.mean([e.episode_return for e in eps]):>12.2f} {np.mean([e.length for e in eps]):>12.1f} {100 * np.mean([e.success for e in eps]):>7.0f}%")
    if episodes:
        e = episodes[0]
        print(f"episode {e.seq}: observations {e.observations.shape} {e.observations.dtype}, actions {e.actions.shape}, "
              f"rewards {e.rewards.shape}, mu {e.mu.shape}, q {e.q.shape}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
