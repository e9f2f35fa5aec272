"""The wire facts of docs/protocol.md, generated from the Rust crate
shm-schemas by `skyfleet schema --python`: do not edit. A test of
shm-schemas fails when this file is not what the crate generates."""

SCHEMA_VERSION = 3
LAYOUT_HASH = 0x6DC423C5B8A4F124

# The observation block: this header, then the sections, each
# 8-aligned, in this order; shapes over the run's capacities.
# (name, numpy type, byte offset); 88 bytes in all.
HEADER = [
    ("schema_version", "<u4", 0),
    ("header_bytes", "<u4", 4),
    ("layout_hash", "<u8", 8),
    ("episode", "<u8", 16),
    ("world", "<u4", 24),
    ("vehicle", "<u4", 28),
    ("decision", "<u4", 32),
    ("time", "<u4", 36),
    ("cap_vehicles", "<u2", 40),
    ("cap_depots", "<u2", 42),
    ("cap_payloads", "<u2", 44),
    ("flags", "<u2", 46),
    ("n_vehicles", "<u2", 48),
    ("n_depots", "<u2", 50),
    ("n_payloads", "<u2", 52),
    ("n_visible_depots", "<u2", 54),
    ("n_communicates", "<u4", 56),
    ("n_visits", "<u4", 60),
    ("n_has", "<u4", 64),
    ("n_assigned_to", "<u4", 68),
    ("n_depends", "<u4", 72),
    ("prev_reward", "<f4", 76),
    ("total_bytes", "<u4", 80),
    ("policy_version", "<u4", 84),
]
HEADER_BYTES = 88
# (name, numpy type, shape as a function of (cap_v, cap_d, cap_p))
SECTIONS = [
    ("vehicle_features", "<f4", lambda cap_v, cap_d, cap_p: (cap_v, 5)),
    ("vehicle_ids", "<u4", lambda cap_v, cap_d, cap_p: (cap_v,)),
    ("depot_features", "<f4", lambda cap_v, cap_d, cap_p: (cap_d, 4)),
    ("depot_in_view", "u1", lambda cap_v, cap_d, cap_p: (cap_d,)),
    ("action_mask", "u1", lambda cap_v, cap_d, cap_p: (cap_d,)),
    ("payload_features", "<f4", lambda cap_v, cap_d, cap_p: (cap_p, 4)),
    ("payload_ids", "<u4", lambda cap_v, cap_d, cap_p: (cap_p,)),
    ("communicates", "<u2", lambda cap_v, cap_d, cap_p: (cap_v * cap_v, 2)),
    ("visits", "<u2", lambda cap_v, cap_d, cap_p: (cap_v * cap_d, 2)),
    ("has", "<u2", lambda cap_v, cap_d, cap_p: (cap_p, 2)),
    ("assigned_to", "<u2", lambda cap_v, cap_d, cap_p: (cap_p * cap_v, 2)),
    ("depends", "<u2", lambda cap_v, cap_d, cap_p: (cap_p, 2)),
]
FLAG_MASK_FALLBACK = 1
FLAG_BOUNDARY = 2
# Capacities and payload sizes are divided by this in the features.
NORM_CAPACITY = 3.0

# (name, numpy type, byte offset); 40 bytes in all.
ACTION_RECORD = [
    ("episode", "<u8", 0),
    ("world", "<u4", 8),
    ("vehicle", "<u4", 12),
    ("decision", "<u4", 16),
    ("depot", "<u4", 20),
    ("log_prob", "<f4", 24),
    ("value", "<f4", 28),
    ("policy_version", "<u4", 32),
    ("_reserved", "<u4", 36),
]
ACTION_RECORD_BYTES = 40
ACTION_WORDS = 5
# (name, numpy type, byte offset); 40 bytes in all.
EPISODE_END = [
    ("episode", "<u8", 0),
    ("world", "<u4", 8),
    ("vehicle", "<u4", 12),
    ("decisions", "<u4", 16),
    ("final_reward", "<f4", 20),
    ("requests", "<u4", 24),
    ("delivered", "<u4", 28),
    ("fleet_reward", "<f4", 32),
    ("n_vehicles", "<u4", 36),
]
EPISODE_END_BYTES = 40
EPISODE_END_WORDS = 5

# Services and nodes: `{run}` the run id, `{shard}` the shard.
META_SERVICE = "skyfleet/{run}/meta"
HEARTBEAT_SERVICE = "skyfleet/{run}/heartbeat"
HELLO_SERVICE = "skyfleet/{run}/hello"
OBS_SERVICE = "skyfleet/{run}/shard/{shard}/obs"
OBS_READY_EVENT = "skyfleet/{run}/shard/{shard}/obs-ready"
ACTIONS_SERVICE = "skyfleet/{run}/shard/{shard}/actions"
ACTIONS_READY_EVENT = "skyfleet/{run}/shard/{shard}/actions-ready"
OUTCOMES_SERVICE = "skyfleet/{run}/shard/{shard}/outcomes"
BOUNDARY_SERVICE = "skyfleet/{run}/shard/{shard}/boundary"
WINDOW_SERVICE = "skyfleet/{run}/window"
WEIGHTS_SERVICE = "skyfleet/{run}/weights"
LEARNER_NODE = "skyfleet/{run}/learner"
DAEMON_NODE = "skyfleet/{run}/daemon"
AGENT_NODE = "skyfleet/{run}/agent/{shard}"
EVENT_OBS_READY = 1
EVENT_STOP = 2
EVENT_ACTIONS_READY = 1
# Batches a batched run's agent may hold unread.
BATCHED_OBS_BORROWED = 8
RUN_TOKEN_ENV = "SKYFLEET_RUN_TOKEN"
# The most shards (agent processes) and worlds a run may have.
MAX_SHARDS = 256
MAX_WORLDS = 65536
# The longest a process polls before it sleeps (microseconds).
MAX_SPIN_US = 10000

# Liveness (milliseconds).
HEARTBEAT_MS = 200
DAEMON_SILENCE_MS = 5000
WATCHER_HELD_MS = 1000
HELLO_TIMEOUT_MS = 30000
STOP_GRACE_MS = 3000

# This user's own iceoryx2 (docs/protocol.md, "Isolation").
RUNTIME_DIR_ENV = "SKYFLEET_RUNTIME_DIR"
PREFIX_FILE = "iox2-prefix"
SHM_DIR = "/dev/shm"
