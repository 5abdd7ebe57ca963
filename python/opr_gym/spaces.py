"""What OPR can train on: Box or Discrete observations, Discrete actions."""

import json

import numpy as np


class UnsupportedSpace(Exception):
    """An environment whose spaces OPR's networks cannot take."""


def flat_len(space):
    """Observation values per step once encoded as float32 (a Discrete observation is one-hot)."""
    from gymnasium import spaces

    if isinstance(space, spaces.Box):
        return int(np.prod(space.shape, dtype=np.int64))
    if isinstance(space, spaces.Discrete):
        return int(space.n)
    raise UnsupportedSpace(f"observation space {space} is not supported (OPR takes Box and Discrete observations)")


def num_actions(space):
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        if space.n > 255:
            raise UnsupportedSpace(f"action space {space} has more than 255 actions (OPR's actions are one byte)")
        if space.start != 0:
            raise UnsupportedSpace(f"action space {space} does not start at 0")
        return int(space.n)
    raise UnsupportedSpace(f"action space {space} is not supported: OPR's algorithms choose among Discrete actions")


def encoder(space):
    """A function writing one observation into a float32 row of `flat_len(space)` values."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        start = int(space.start)

        def one_hot(obs, row):
            row[:] = 0.0
            row[int(obs) - start] = 1.0

        return one_hot

    def flat(obs, row):
        row[:] = np.asarray(obs, dtype=np.float32).reshape(-1)

    return flat


def spec(env_id):
    """The spec OPR needs: observation length, actions, episode step limit."""
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        max_steps = env.spec.max_episode_steps if env.spec is not None else None
        return {
            "id": env_id,
            "obs_len": flat_len(env.observation_space),
            "num_actions": num_actions(env.action_space),
            "max_steps": int(max_steps) if max_steps else 0,
        }
    finally:
        env.close()


def spec_json(env_id):
    return json.dumps(spec(env_id))
