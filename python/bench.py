"""Decisions per second of random allowed actions through `parallel_env`
and `vector_env`, beside `skyfleet bench` (in-process, one core) in the
same run. Use release binaries:

    SKYFLEET_BIN_DIR=target/release .venv/bin/python python/bench.py --seconds 5
"""

import argparse
import json
import subprocess
import time

import numpy as np

import skyfleet
from skyfleet._run import find_binary


def parallel_rate(preset, seconds, spin_us, busy_poll):
    env = skyfleet.parallel_env(preset=preset, seed=0, spin_us=spin_us, busy_poll=busy_poll)
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        obs, _ = env.reset()
        while env.agents:
            acts = {}
            for a, o in obs.items():
                allowed = np.flatnonzero(o["action_mask"])
                acts[a] = int(allowed[rng.integers(len(allowed))])
            n += len(acts)
            obs, *_ = env.step(acts)
    rate = n / (time.perf_counter() - t0)
    env.close()
    return rate


def vector_rate(preset, worlds, seconds, spin_us, busy_poll, pipeline=False):
    venv = skyfleet.vector_env(num_worlds=worlds, preset=preset, seed=0, spin_us=spin_us, busy_poll=busy_poll, pipeline=pipeline)
    rng = np.random.default_rng(0)
    b = venv.reset()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        n += len(b)
        b = venv.step(skyfleet.random_batch(b.obs, rng))
    rate = n / (time.perf_counter() - t0)
    venv.close()
    return rate


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="train-oneshot")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--worlds", type=int, nargs="+", default=[16, 64, 256])
    ap.add_argument("--spin-us", type=int, default=0, help="spin this long on the obs stream before sleeping on its event")
    ap.add_argument("--busy-poll", action="store_true", help="the daemon spins instead of sleeping on its event")
    args = ap.parse_args()
    out = subprocess.run(
        [find_binary("skyfleet"), "bench", "--preset", args.preset, "--seconds", str(args.seconds), "--json"],
        capture_output=True, text=True, check=True,
    )
    rust = json.loads(out.stdout)
    rows = {"preset": args.preset, "spin_us": args.spin_us, "busy_poll": args.busy_poll, "in_process": rust.get("decisions_per_s", rust)}
    rows["parallel_env"] = parallel_rate(args.preset, args.seconds, args.spin_us, args.busy_poll)
    rows["vector_env"] = {w: vector_rate(args.preset, w, args.seconds, args.spin_us, args.busy_poll) for w in args.worlds}
    rows["vector_env_pipelined"] = {
        w: vector_rate(args.preset, w, args.seconds, args.spin_us, args.busy_poll, pipeline=True) for w in args.worlds if w >= 2
    }
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
