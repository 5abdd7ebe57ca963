"""The wire layout between an OPR actor and this worker (the Rust side: `opr_proto::gym`).

Little-endian, both payloads 8-byte aligned. A request: magic "OPRG", u16 version, u16 op
(RESET: the listed environments; STEP: all of them), u32 count, u32 reserved, then u64 seeds
[count] (RESET: each environment's seed; STEP: the seed an environment resets with if its episode
ends now), then u32 values [count] (RESET: environment indices; STEP: actions). A reply: magic,
version, u16 status (OK or ERROR), u32 count, u32 obs_len, then for ERROR a u32 length and that
much UTF-8 text; for RESET the float32 observations [count × obs_len]; for STEP the observations
to act on next (a new episode's first where one ended), the observations the step ended in,
float32 rewards [count] and u8 flags [count] (TERMINATED, TRUNCATED, SUCCESS).
"""

import numpy as np

MAGIC = int.from_bytes(b"OPRG", "little")
VERSION = 1
OP_RESET = 1
OP_STEP = 2
STATUS_OK = 0
STATUS_ERROR = 1
HEADER = 16
TERMINATED, TRUNCATED, SUCCESS = 1, 2, 4

_HEADER = np.dtype([("magic", "<u4"), ("version", "<u2"), ("op", "<u2"), ("count", "<u4"), ("reserved", "<u4")])
_REPLY = np.dtype([("magic", "<u4"), ("version", "<u2"), ("status", "<u2"), ("count", "<u4"), ("obs_len", "<u4")])


class BadRequest(Exception):
    pass


def parse_request(buf):
    """(op, seeds, values) from a request's bytes (numpy views, no copy)."""
    if len(buf) < HEADER:
        raise BadRequest(f"a request of {len(buf)} bytes is shorter than its header")
    h = np.frombuffer(buf, dtype=_HEADER, count=1)[0]
    if int(h["magic"]) != MAGIC or int(h["version"]) != VERSION:
        raise BadRequest("a request without OPR's magic and version 1 (an actor of another build?)")
    op, count = int(h["op"]), int(h["count"])
    if op not in (OP_RESET, OP_STEP):
        raise BadRequest(f"unknown op {op}")
    if len(buf) != HEADER + 12 * count:
        raise BadRequest(f"a request for {count} environments has {len(buf)} bytes, not {HEADER + 12 * count}")
    seeds = np.frombuffer(buf, dtype="<u8", count=count, offset=HEADER)
    values = np.frombuffer(buf, dtype="<u4", count=count, offset=HEADER + 8 * count)
    return op, seeds, values


def reply_len(op, count, obs_len):
    if op == OP_RESET:
        return HEADER + 4 * count * obs_len
    return HEADER + 8 * count * obs_len + 5 * count


def write_header(out, status, count, obs_len):
    h = np.frombuffer(out, dtype=_REPLY, count=1)
    h["magic"], h["version"], h["status"], h["count"], h["obs_len"] = MAGIC, VERSION, status, count, obs_len


def reply_views(out, op, count, obs_len):
    """Numpy views into a reply's bytes: (obs, final_obs, rewards, flags); the last three are None for RESET."""
    n = count * obs_len
    obs = np.frombuffer(out, dtype="<f4", count=n, offset=HEADER).reshape(count, obs_len)
    if op == OP_RESET:
        return obs, None, None, None
    final = np.frombuffer(out, dtype="<f4", count=n, offset=HEADER + 4 * n).reshape(count, obs_len)
    rewards = np.frombuffer(out, dtype="<f4", count=count, offset=HEADER + 8 * n)
    flags = np.frombuffer(out, dtype=np.uint8, count=count, offset=HEADER + 8 * n + 4 * count)
    return obs, final, rewards, flags


def error_bytes(message):
    text = message.encode("utf-8")[:4000]
    out = bytearray(HEADER + 4 + len(text))
    write_header(out, STATUS_ERROR, 0, 0)
    out[HEADER:HEADER + 4] = len(text).to_bytes(4, "little")
    out[HEADER + 4:] = text
    return bytes(out)
