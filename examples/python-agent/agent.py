"""A skyfleet agent in Python: the greedy rule, over iceoryx2 shared memory.

Written from docs/protocol.md alone. `skyfleet rollout --agent-cmd
".venv/bin/python examples/python-agent/agent.py"` starts one per worker slot
and appends `--run-id R --shard S`.

Greedy: the nearest depot in view with a payload the vehicle can carry, else
the nearest depot out of view, else the nearest depot; squared distances in
IEEE doubles on the block's f32 coordinates, ties by depot id -- exactly
`world::baselines::Greedy`.
"""

import argparse
import ctypes
import json
import os
import struct
import sys
import time

import iceoryx2 as iox2

SCHEMA_VERSION = 3
LAYOUT_HASH = 0x6DC423C5B8A4F124
EVENT_OBS_READY = 1
EVENT_STOP = 2
EVENT_ACTIONS_READY = 1
DAEMON_SILENCE_S = 5.0  # the daemon beats every 0.2 s (protocol.md)

HEADER = struct.Struct("<IIQQIIIIHHHHHHHHIIIIIfII")  # 88 bytes, protocol.md


def align8(n):
    return (n + 7) & ~7


def sections(cap_v, cap_d, cap_p):
    """Byte offsets of every section, in protocol order."""
    sizes = [
        ("vehicle_features", cap_v * 5 * 4),
        ("vehicle_ids", cap_v * 4),
        ("depot_features", cap_d * 4 * 4),
        ("depot_in_view", cap_d),
        ("action_mask", cap_d),
        ("payload_features", cap_p * 4 * 4),
        ("payload_ids", cap_p * 4),
        ("communicates", cap_v * cap_v * 4),
        ("visits", cap_v * cap_d * 4),
        ("has", cap_p * 4),
        ("assigned_to", cap_p * cap_v * 4),
        ("depends", cap_p * 4),
    ]
    at, out = align8(HEADER.size), {}
    for name, size in sizes:
        out[name] = at
        at = align8(at + size)
    return out


def open_pubsub(node, name, element):
    service_name = iox2.ServiceName.new(name)
    return node.service_builder(service_name).publish_subscribe(iox2.Slice[element]).open()


def open_event(node, name):
    return node.service_builder(iox2.ServiceName.new(name)).event().open()


def payload_view(sample):
    """The sample's bytes, read in place (no copy)."""
    payload = sample.payload()
    nbytes = payload.len() * ctypes.sizeof(payload.contained_type)
    return memoryview((ctypes.c_char * nbytes).from_address(payload.data_ptr)).cast("B")


def wait_for_meta(node, run_id):
    name = f"skyfleet/{run_id}/meta"
    for _ in range(3000):
        try:
            service = open_pubsub(node, name, ctypes.c_uint8)
            break
        except iox2.PublishSubscribeOpenError:  # not made yet
            node.wait(iox2.Duration.from_millis(10))
    else:
        raise SystemExit(f"python agent: no run metadata at {name}")
    subscriber = service.subscriber_builder().create()
    for _ in range(6000):
        sample = subscriber.receive()
        if sample is not None:
            return json.loads(bytes(payload_view(sample)))
        node.wait(iox2.Duration.from_millis(5))
    raise SystemExit("python agent: the run's metadata never came")


def greedy(block, offsets):
    """Returns (header tuple, chosen depot) for one observation block."""
    h = HEADER.unpack_from(block, 0)
    n_depots, n_payloads, n_has = h[13], h[14], h[18]
    ego = struct.unpack_from("<5f", block, offsets["vehicle_features"])
    x, y, cap = ego[2], ego[3], round(ego[4] * 3)
    depots = [struct.unpack_from("<4f", block, offsets["depot_features"] + 16 * d) for d in range(n_depots)]
    in_view = block[offsets["depot_in_view"] : offsets["depot_in_view"] + n_depots]
    carriable = [False] * n_depots
    for e in range(n_has):
        p, d = struct.unpack_from("<HH", block, offsets["has"] + 4 * e)
        size = struct.unpack_from("<f", block, offsets["payload_features"] + 16 * p + 12)[0]
        if p < n_payloads and round(size * 3) <= cap:
            carriable[d] = True

    def nearest(keep):
        best = None
        for d in range(n_depots):
            if keep(d):
                dx, dy = depots[d][0] - x, depots[d][1] - y
                key = (dx * dx + dy * dy, d)
                if best is None or key < best:
                    best = key
        return None if best is None else best[1]

    choice = nearest(lambda d: carriable[d])
    if choice is None:
        choice = nearest(lambda d: in_view[d] == 0)
    if choice is None:
        choice = nearest(lambda d: True)
    return h, choice


def private_config():
    """This user's own iceoryx2 (docs/protocol.md, "Isolation"); the launcher made both parts."""
    d = os.environ.get("SKYFLEET_RUNTIME_DIR") or (
        os.path.join(os.environ["XDG_RUNTIME_DIR"], "skyfleet")
        if os.environ.get("XDG_RUNTIME_DIR") else f"/tmp/skyfleet-{os.geteuid()}")
    with open(os.path.join(d, "iox2-prefix")) as f:
        prefix = f.read().strip()
    config = iox2.config.default()
    config.global_cfg.root_path = iox2.Path.new(os.path.join(d, "iceoryx2") + "/")
    config.global_cfg.prefix = iox2.FileName.new(prefix)
    return config


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-id", default=os.environ.get("SKYFLEET_RUN_ID"))
    ap.add_argument("--shard", type=int, default=int(os.environ.get("SKYFLEET_SHARD", "0")))
    args = ap.parse_args()
    run, shard = args.run_id, args.shard
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = (
        iox2.NodeBuilder.new()
        .config(private_config())
        .name(iox2.NodeName.new(f"skyfleet/{run}/agent/{shard}"))
        .create(iox2.ServiceType.Ipc)
    )
    meta = wait_for_meta(node, run)
    if meta["schema_version"] != SCHEMA_VERSION or meta["layout_hash"] != LAYOUT_HASH:
        print(
            f"python agent: refused to join run {run}: schema {meta['schema_version']} / "
            f"layout hash {meta['layout_hash']:#018x}, this agent speaks {SCHEMA_VERSION} / {LAYOUT_HASH:#018x}",
            file=sys.stderr,
        )
        return 3
    offsets = sections(meta["cap_vehicles"], meta["cap_depots"], meta["cap_payloads"])

    base = f"skyfleet/{run}/shard/{shard}"
    subscriber = open_pubsub(node, f"{base}/obs", ctypes.c_uint64).subscriber_builder().create()
    actions = open_pubsub(node, f"{base}/actions", ctypes.c_uint64)
    publisher = (
        actions.publisher_builder()
        .initial_max_slice_len(5 * 1024)
        .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
        .create()
    )
    listener = open_event(node, f"{base}/obs-ready").listener_builder().create()
    notifier = open_event(node, f"{base}/actions-ready").notifier_builder().create()

    hello = json.dumps(
        {
            "run_id": run,
            "shard": shard,
            "schema_version": SCHEMA_VERSION,
            "layout_hash": LAYOUT_HASH,
            "pid": os.getpid(),
            "agent": "python greedy",
            # The launcher's secret for this run: without it the hello is refused.
            "token": os.environ.get("SKYFLEET_RUN_TOKEN", ""),
        }
    ).encode()
    hello_pub = open_pubsub(node, f"skyfleet/{run}/hello", ctypes.c_uint8).publisher_builder().initial_max_slice_len(4096).create()
    sample = hello_pub.loan_slice_uninit(len(hello))
    for i, b in enumerate(hello):
        sample.payload()[i] = b
    sample.assume_init().send()

    heartbeat = open_pubsub(node, f"skyfleet/{run}/heartbeat", ctypes.c_uint64).subscriber_builder().create()
    quiet_since, last_look = None, time.monotonic()
    stop = False
    while not stop:
        for event in listener.timed_wait(iox2.Duration.from_millis(100)):
            if event.id.as_value == EVENT_STOP:
                stop = True
        records = []
        while True:
            obs = subscriber.receive()
            if obs is None:
                break
            h, depot = greedy(payload_view(obs), offsets)
            episode, world, vehicle, decision = h[3], h[4], h[5], h[6]
            records += [episode, world | vehicle << 32, decision | depot << 32, 0, 0]
            del obs
        if not records:
            # A daemon that stops beating is hung, stopped or dead: leave.
            beat = False
            while (sample := heartbeat.receive()) is not None:
                sample.delete()
                beat = True
            now = time.monotonic()
            # Silence counts from the first empty look (after any pause of this process).
            held, last_look = now - last_look > 1.0, now
            quiet_since = None if beat else (now if held else quiet_since or now)
            if not stop and quiet_since is not None and now - quiet_since > DAEMON_SILENCE_S:
                print(f"python agent: the daemon has not beaten for {now - quiet_since:.1f} s (hung, stopped or gone); exiting", file=sys.stderr)
                return 4
            continue
        out = publisher.loan_slice_uninit(len(records))
        words = out.payload()
        for i, w in enumerate(records):
            words[i] = w
        out.assume_init().send()
        notifier.notify_with_custom_event_id(iox2.EventId.new(EVENT_ACTIONS_READY))
    return 0


if __name__ == "__main__":
    sys.exit(main())
