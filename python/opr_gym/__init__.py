"""OPR's environment worker: gymnasium environments stepped for an OPR actor process.

The actor (Rust) keeps its batched policy inference; once per step it sends every agent's action
in one request over iceoryx2 shared memory, and this worker answers with the observations,
rewards and episode ends of all its environments (`opr_gym.worker`). `python -m opr_gym spec ID`
tells OPR what an environment's observations and actions look like (`opr_gym.spaces`).
"""

__version__ = "0.1.0"
