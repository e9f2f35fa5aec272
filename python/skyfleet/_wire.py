"""The wire layout of docs/protocol.md as numpy dtypes, built from the
generated `_schema` module (the Rust crate's own facts).

A whole observation block is one numpy record (`block_dtype`), so a batch
sample of the daemon reads as a record array in place: every field a view
on shared memory, no copy.
"""

from __future__ import annotations

import numpy as np

from ._schema import (  # noqa: F401 (re-exported: the package reads the wire facts here)
    ACTION_RECORD,
    ACTION_RECORD_BYTES,
    ACTION_WORDS,
    ACTIONS_READY_EVENT,
    ACTIONS_SERVICE,
    AGENT_NODE,
    BATCHED_OBS_BORROWED,
    DAEMON_SILENCE_MS,
    EPISODE_END,
    EPISODE_END_BYTES,
    EVENT_ACTIONS_READY,
    EVENT_OBS_READY,
    EVENT_STOP,
    FLAG_BOUNDARY,
    FLAG_MASK_FALLBACK,
    HEADER,
    HEADER_BYTES,
    HEARTBEAT_SERVICE,
    HELLO_SERVICE,
    HELLO_TIMEOUT_MS,
    LAYOUT_HASH,
    MAX_SHARDS,
    MAX_SPIN_US,
    MAX_WORLDS,
    META_SERVICE,
    NORM_CAPACITY,
    OBS_READY_EVENT,
    OBS_SERVICE,
    OUTCOMES_SERVICE,
    RUN_TOKEN_ENV,
    SCHEMA_VERSION,
    SECTIONS,
    STOP_GRACE_MS,
    WATCHER_HELD_MS,
)

DAEMON_SILENCE_S = DAEMON_SILENCE_MS / 1000
WATCHER_HELD_S = WATCHER_HELD_MS / 1000


class Silence:
    """How long a watched process has given no sign of life: Rust's
    `shm_schemas::run::Silence`, look for look. The clock restarts at a
    sign, and at a look long after the last one (the watcher itself was
    held: a long step, Ctrl-Z), so the watcher's own pause is no silence."""

    def __init__(self, now: float):
        self._since = now
        self._last_look = now

    def look(self, now: float, sign: bool) -> float:
        """One look at `now` (seconds, monotonic); `sign`: a sign of life
        came since the last look. Returns the silence in seconds."""
        held = now - self._last_look > WATCHER_HELD_S
        self._last_look = now
        if sign or held:
            self._since = now
        return max(0.0, now - self._since)

# The masks are u8 on the wire and int8 here: the same bytes (0 or 1), and
# the type gymnasium's `Discrete.sample(mask)` and PettingZoo's tests take.
_PRESENTED = {"action_mask": "i1", "depot_in_view": "i1"}


def sections(cap_v: int, cap_d: int, cap_p: int) -> list[tuple[str, str, tuple[int, ...]]]:
    """(name, numpy type, shape) of every section, in protocol order."""
    return [(name, _PRESENTED.get(name, fmt), shape(cap_v, cap_d, cap_p)) for name, fmt, shape in SECTIONS]


def _align8(n: int) -> int:
    return (n + 7) & ~7


def _record(fields: list[tuple[str, str, int]], itemsize: int) -> np.dtype:
    return np.dtype({
        "names": [f[0] for f in fields],
        "formats": [f[1] for f in fields],
        "offsets": [f[2] for f in fields],
        "itemsize": itemsize,
    })


def block_dtype(cap_v: int, cap_d: int, cap_p: int, obs_words: int) -> np.dtype:
    """One observation block as a numpy record, `obs_words` u64 words long."""
    names, formats, offsets = [], [], []
    for name, fmt, offset in HEADER:
        names.append(name)
        formats.append(fmt)
        offsets.append(offset)
    at = _align8(HEADER_BYTES)
    for name, fmt, shape in sections(cap_v, cap_d, cap_p):
        names.append(name)
        formats.append((np.dtype(fmt), shape))
        offsets.append(at)
        at = _align8(at + np.dtype(fmt).itemsize * int(np.prod(shape)))
    if at > obs_words * 8:
        raise ValueError(f"the layout needs {at} bytes, the run's blocks have {obs_words * 8}")
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": obs_words * 8})


ACTION_DTYPE = _record(ACTION_RECORD, ACTION_RECORD_BYTES)
EPISODE_END_DTYPE = _record(EPISODE_END, EPISODE_END_BYTES)

assert ACTION_DTYPE.itemsize == 8 * ACTION_WORDS
