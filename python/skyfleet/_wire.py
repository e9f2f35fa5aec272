"""The wire layout of docs/protocol.md as numpy dtypes.

A whole observation block is one numpy record (`block_dtype`), so a batch
sample of the daemon reads as a record array in place: every field a view
on shared memory, no copy.
"""

import numpy as np

SCHEMA_VERSION = 3
# shm_schemas::run::DAEMON_SILENCE_MS: a daemon silent this long is hung or stopped.
DAEMON_SILENCE_S = 5.0
# shm_schemas::run::WATCHER_HELD_MS: looks further apart mean this process was held.
WATCHER_HELD_S = 1.0
LAYOUT_HASH = 0x6DC423C5B8A4F124
EVENT_OBS_READY = 1
EVENT_STOP = 2
EVENT_ACTIONS_READY = 1
HEADER_BYTES = 88
ACTION_WORDS = 5
FLAG_ALL_MASKED = 1

HEADER = [
    ("schema_version", "<u4"),
    ("header_bytes", "<u4"),
    ("layout_hash", "<u8"),
    ("episode", "<u8"),
    ("world", "<u4"),
    ("vehicle", "<u4"),
    ("decision", "<u4"),
    ("time", "<u4"),
    ("cap_vehicles", "<u2"),
    ("cap_depots", "<u2"),
    ("cap_payloads", "<u2"),
    ("flags", "<u2"),
    ("n_vehicles", "<u2"),
    ("n_depots", "<u2"),
    ("n_payloads", "<u2"),
    ("n_visible_depots", "<u2"),
    ("n_communicates", "<u4"),
    ("n_visits", "<u4"),
    ("n_has", "<u4"),
    ("n_assigned_to", "<u4"),
    ("n_depends", "<u4"),
    ("prev_reward", "<f4"),
    ("total_bytes", "<u4"),
    ("policy_version", "<u4"),
]

def sections(cap_v, cap_d, cap_p):
    """(name, dtype, shape) of every section, in protocol order."""
    return [
        ("vehicle_features", "<f4", (cap_v, 5)),
        ("vehicle_ids", "<u4", (cap_v,)),
        ("depot_features", "<f4", (cap_d, 4)),
        ("depot_in_view", "u1", (cap_d,)),
        ("action_mask", "u1", (cap_d,)),
        ("payload_features", "<f4", (cap_p, 4)),
        ("payload_ids", "<u4", (cap_p,)),
        ("communicates", "<u2", (cap_v * cap_v, 2)),
        ("visits", "<u2", (cap_v * cap_d, 2)),
        ("has", "<u2", (cap_p, 2)),
        ("assigned_to", "<u2", (cap_p * cap_v, 2)),
        ("depends", "<u2", (cap_p, 2)),
    ]


def _align8(n):
    return (n + 7) & ~7


def block_dtype(cap_v, cap_d, cap_p, obs_words):
    """One observation block as a numpy record, `obs_words` u64 words long."""
    names, formats, offsets = [], [], []
    at = 0
    for name, fmt in HEADER:
        names.append(name)
        formats.append(fmt)
        offsets.append(at)
        at += np.dtype(fmt).itemsize
    assert at == HEADER_BYTES, at
    at = _align8(at)
    for name, fmt, shape in sections(cap_v, cap_d, cap_p):
        names.append(name)
        formats.append((np.dtype(fmt), shape))
        offsets.append(at)
        at = _align8(at + np.dtype(fmt).itemsize * int(np.prod(shape)))
    if at > obs_words * 8:
        raise ValueError(f"the layout needs {at} bytes, the run's blocks have {obs_words * 8}")
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": obs_words * 8})


ACTION_DTYPE = np.dtype(
    [
        ("episode", "<u8"),
        ("world", "<u4"),
        ("vehicle", "<u4"),
        ("decision", "<u4"),
        ("depot", "<u4"),
        ("log_prob", "<f4"),
        ("value", "<f4"),
        ("policy_version", "<u4"),
        ("reserved", "<u4"),
    ]
)

EPISODE_END_DTYPE = np.dtype(
    [
        ("episode", "<u8"),
        ("world", "<u4"),
        ("vehicle", "<u4"),
        ("decisions", "<u4"),
        ("final_reward", "<f4"),
        ("requests", "<u4"),
        ("delivered", "<u4"),
        ("fleet_reward", "<f4"),
        ("n_vehicles", "<u4"),
    ]
)

assert ACTION_DTYPE.itemsize == 8 * ACTION_WORDS
assert EPISODE_END_DTYPE.itemsize == 40
