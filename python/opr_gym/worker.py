"""The environment worker: serves one OPR actor process's requests until it goes away."""

import ctypes
import os
import signal
import sys

import numpy as np

from . import protocol as p
from .spaces import encoder, flat_len, num_actions


def _die_with_parent():
    """Linux: the worker is sent SIGTERM when the actor that started it dies."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Envs:
    """`count` gymnasium environments, stepped in one call, each reset with the seed it is given."""

    def __init__(self, env_id, count):
        import gymnasium as gym

        self.envs = [gym.make(env_id) for _ in range(count)]
        space = self.envs[0].observation_space
        self.obs_len = flat_len(space)
        num_actions(self.envs[0].action_space)
        self.encode = encoder(space)
        self.steps = np.zeros(count, dtype=np.int64)

    def reset(self, seeds, indices, obs):
        for row, (seed, i) in enumerate(zip(seeds.tolist(), indices.tolist())):
            if i >= len(self.envs):
                raise p.BadRequest(f"environment {i} of {len(self.envs)}")
            o, _ = self.envs[i].reset(seed=seed)
            self.encode(o, obs[row])

    def step(self, seeds, actions, obs, final, rewards, flags):
        if len(actions) != len(self.envs):
            raise p.BadRequest(f"a step for {len(actions)} environments; this worker has {len(self.envs)}")
        for i, (env, a) in enumerate(zip(self.envs, actions.tolist())):
            o, r, terminated, truncated, info = env.step(a)
            rewards[i] = r
            f = (p.TERMINATED if terminated else 0) | (p.TRUNCATED if truncated else 0)
            if terminated or truncated:
                if info.get("is_success") or info.get("success"):
                    f |= p.SUCCESS
                self.encode(o, final[i])
                o, _ = env.reset(seed=int(seeds[i]))
                self.encode(o, obs[i])
            else:
                self.encode(o, obs[i])
                final[i] = obs[i]
            flags[i] = f


def _open(prefix, service, node_name):
    """The actor's services (it made them before starting this worker)."""
    import iceoryx2 as iox2

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(prefix)
    node = iox2.NodeBuilder.new().config(config).name(iox2.NodeName.new(node_name)).signal_handling_mode(iox2.SignalHandlingMode.Disabled).create(iox2.ServiceType.Ipc)
    u8 = iox2.Slice[ctypes.c_uint8]
    rr = (
        node.service_builder(iox2.ServiceName.new(service))
        .request_response(u8, u8)
        .request_payload_alignment(iox2.Alignment.new(8))
        .response_payload_alignment(iox2.Alignment.new(8))
        .open()
    )
    server = rr.server_builder().initial_max_slice_len(4096).allocation_strategy(iox2.AllocationStrategy.PowerOfTwo).create()

    def event(name):
        return node.service_builder(iox2.ServiceName.new(f"{service}/{name}")).event().open()

    listener = event("wake-worker").listener_builder().create()
    notifier = event("wake-actor").notifier_builder().create()
    return node, server, listener, notifier


def _send(request, data_len, fill):
    response = request.loan_slice_uninit(data_len)
    out = np.ctypeslib.as_array((ctypes.c_uint8 * data_len).from_address(response.payload_ptr))
    fill(out)
    response.assume_init().send()


def protocol_stdout():
    """The real stdout, for the lines the actor reads; what anything else prints (an environment,
    a library's banner) goes to stderr, the actor's log, and cannot be taken for them."""
    sys.stdout.flush()
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    return out


def _alive(pid):
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def serve(env_id, count, prefix, service, parent):
    import iceoryx2 as iox2

    _die_with_parent()
    out = protocol_stdout()
    envs = Envs(env_id, count)
    node, server, listener, notifier = _open(prefix, service, f"gym-{os.getpid()}")
    # Ready: the actor waits for this line before its first request.
    print(f"ready {envs.obs_len}", file=out, flush=True)
    wait = iox2.Duration.from_millis(200)
    # The actor is gone (and its parent-death signal was missed): stop.
    while _alive(parent) and os.getppid() != 1:
        listener.timed_wait(wait)
        while True:
            request = server.receive()
            if request is None:
                break
            payload = request.payload()
            buf = payload.as_memory_view()
            try:
                op, seeds, values = p.parse_request(buf)
                if op == p.OP_RESET:
                    _send(request, p.reply_len(op, len(seeds), envs.obs_len), lambda out: _reset(envs, out, seeds, values))
                else:
                    _send(request, p.reply_len(op, len(seeds), envs.obs_len), lambda out: _step(envs, out, seeds, values))
            except p.BadRequest as e:
                text = p.error_bytes(str(e))
                _send(request, len(text), lambda out: out.__setitem__(slice(None), np.frombuffer(text, dtype=np.uint8)))
            del buf, payload, request
            notifier.notify()


def _reset(envs, out, seeds, indices):
    p.write_header(out, p.STATUS_OK, len(seeds), envs.obs_len)
    obs, _, _, _ = p.reply_views(out, p.OP_RESET, len(seeds), envs.obs_len)
    envs.reset(seeds, indices, obs)


def _step(envs, out, seeds, actions):
    p.write_header(out, p.STATUS_OK, len(seeds), envs.obs_len)
    obs, final, rewards, flags = p.reply_views(out, p.OP_STEP, len(seeds), envs.obs_len)
    envs.step(seeds, actions, obs, final, rewards, flags)


def main(argv):
    import argparse

    ap = argparse.ArgumentParser(prog="python -m opr_gym worker", description="Steps gymnasium environments for one OPR actor process (started by the actor).")
    ap.add_argument("--env", required=True, help="gymnasium environment id, e.g. CartPole-v1")
    ap.add_argument("--envs", type=int, required=True, help="environments (the actor's agents)")
    ap.add_argument("--prefix", required=True, help="iceoryx2 prefix of the actor's private services")
    ap.add_argument("--service", required=True, help="the request-response service to serve")
    ap.add_argument("--parent", type=int, required=True, help="the actor's pid: the worker ends when it does")
    a = ap.parse_args(argv)
    try:
        serve(a.env, a.envs, a.prefix, a.service, a.parent)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
