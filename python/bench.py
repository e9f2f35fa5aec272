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
from pettingzoo import ParallelEnv

import skyfleet
from skyfleet._run import find_binary
from skyfleet.vector import OBS_FIELDS


def play_random(env, seconds, rng):
    """Decisions a second of random allowed actions (deciders counted)."""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        obs, infos = env.reset()
        while env.agents:
            acts = {}
            for a, o in obs.items():
                if infos[a]["deciding"]:
                    allowed = np.flatnonzero(o["action_mask"])
                    acts[a] = int(allowed[rng.integers(len(allowed))])
                    n += 1
                else:
                    acts[a] = 0
            obs, _, _, _, infos = env.step(acts)
    return n / (time.perf_counter() - t0)


class DictsOnlyEnv(ParallelEnv):
    """A trivial PettingZoo env: it replays one recorded episode's
    observation blocks and builds the dicts `parallel_env`'s default form
    returns (every vehicle, a view a field, the idle vehicles' last
    observation masked), with no daemon and no checks: what the dicts alone
    cost in Python."""

    def __init__(self, steps, n_vehicles, dtype):
        self.steps, self.dtype = steps, dtype
        self.possible_agents = [f"vehicle_{v}" for v in range(n_vehicles)]
        self.agents = []

    def _dicts(self, records):
        names = self.possible_agents
        obs, rewards, infos = {}, {}, {}
        decisions = records["decision"].tolist()
        rewards_of = records["prev_reward"].tolist()
        times = records["time"].tolist()
        for i, v in enumerate(records["vehicle"].tolist()):
            o = obs[names[v]] = {name: records[name][i, ...] for name in OBS_FIELDS}
            self.idle[v] = dict(o, action_mask=self.no_mask)
            rewards[names[v]] = rewards_of[i] if decisions[i] else 0.0
            infos[names[v]] = {"deciding": True, "decision": decisions[i], "time": times[i]}
        for v, a in enumerate(names):
            if a not in obs:
                obs[a], rewards[a], infos[a] = self.idle[v], 0.0, {"deciding": False}
        self.agents = names[:]
        return obs, rewards, infos

    def reset(self, seed=None, options=None):
        self.at = 0
        blank = np.zeros(1, dtype=self.dtype)
        self.no_mask = blank["action_mask"][0].copy()
        self.idle = [{name: blank[name][0, ...] for name in OBS_FIELDS}] * len(self.possible_agents)
        obs, _, infos = self._dicts(self.steps[0])
        return obs, infos

    def step(self, actions):
        self.at += 1
        obs, rewards, infos = self._dicts(self.steps[self.at])
        done = dict.fromkeys(obs, False)
        if self.at == len(self.steps) - 1:
            self.agents = []
        return obs, rewards, done, dict(done), infos


def parallel_rate(preset, seconds, spin, busy_poll):
    """`parallel_env` in its default form, then the trivial env on the same
    episode's blocks, each for `seconds`."""
    env = skyfleet.parallel_env(preset=preset, seed=0, busy_poll=busy_poll, **spin)
    rate = play_random(env, seconds, np.random.default_rng(0))
    # One episode's blocks, as they came, for the trivial env.
    steps = []
    obs, infos = env.reset(seed=0)
    while env.agents:
        steps.append(env._records.copy())
        obs, _, _, _, infos = env.step({a: int(np.flatnonzero(o["action_mask"])[0]) if infos[a]["deciding"] else 0 for a, o in obs.items()})
    trivial = DictsOnlyEnv(steps, len(env.possible_agents), env._run.dtype)
    env.close()
    return rate, play_random(trivial, seconds, np.random.default_rng(0))


def vector_rate(preset, worlds, seconds, spin, busy_poll, pipeline=False):
    venv = skyfleet.vector_env(num_worlds=worlds, preset=preset, seed=0, busy_poll=busy_poll, pipeline=pipeline, **spin)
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
    ap.add_argument("--spin-us", type=int, default=None, help="spin this long on the obs stream before sleeping on its event (default: each env's own)")
    ap.add_argument("--busy-poll", action="store_true", help="the daemon spins instead of sleeping on its event")
    args = ap.parse_args()
    out = subprocess.run(
        [find_binary("skyfleet"), "bench", "--preset", args.preset, "--seconds", str(args.seconds), "--json"],
        capture_output=True, text=True, check=True,
    )
    rust = json.loads(out.stdout)
    rows = {"preset": args.preset, "spin_us": args.spin_us, "busy_poll": args.busy_poll, "in_process": rust.get("decisions_per_s", rust)}
    spin = {} if args.spin_us is None else {"spin_us": args.spin_us}
    rows["parallel_env"], rows["trivial_parallel_env"] = parallel_rate(args.preset, args.seconds, spin, args.busy_poll)
    rows["vector_env"] = {w: vector_rate(args.preset, w, args.seconds, spin, args.busy_poll) for w in args.worlds}
    rows["vector_env_pipelined"] = {
        w: vector_rate(args.preset, w, args.seconds, spin, args.busy_poll, pipeline=True) for w in args.worlds if w >= 2
    }
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
