"""`parallel_env`: one world as a PettingZoo ParallelEnv. Agents are the
fleet's vehicles; a step is an active timestep of the world."""

import functools
import os
import subprocess

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from . import _wire as wire
from ._run import Run, find_binary
from .errors import ActionError, SkyfleetError
from .vector import OBS_FIELDS


def agent_name(vehicle):
    return f"vehicle_{vehicle}"


class SkyfleetParallelEnv(ParallelEnv):
    """One skyfleet world, its episodes one after another.

    By default only the vehicles that decide at this active timestep are in
    `agents` and in the step's dicts (a vehicle in flight comes back when it
    lands and decides again); `reward` is what the vehicle's previous
    decision earned, paid with its next observation, and at the episode's
    end every vehicle gets what its last decision earned, with
    `terminations` True. `every_vehicle=True` keeps the whole fleet in
    every dict instead (what PettingZoo's API test and tools that need a
    fixed agent set expect): a vehicle that is not deciding sees its last
    observation with an all-zero `action_mask`, `infos[a]["deciding"]` is
    False, and its action is ignored.

    Observations are dicts of numpy arrays padded to the run's capacities
    (the counts `n_vehicles`, `n_payloads`, `n_communicates`, ... say how
    many rows are meaningful): views on the daemon's shared-memory sample,
    valid while referenced (at most 8 steps' worth at once; copy what you
    keep longer, or pass `copy=True`).
    """

    metadata = {"name": "skyfleet_v0", "render_modes": ["svg"], "is_parallelizable": True}

    def __init__(self, preset=None, config=None, seed=0, episodes=None, render_mode=None, every_vehicle=False, copy=False, daemon=None, spin_us=0, **run_options):
        if render_mode not in (None, "svg"):
            raise ValueError(f"render_mode = {render_mode!r}: allowed None or 'svg'")
        self.render_mode = render_mode
        self._renderer = None
        self.every_vehicle = every_vehicle
        self.copy = copy
        self._world = dict(preset=preset, config=config, episodes=episodes, daemon=daemon, spin_us=spin_us, render=render_mode == "svg", **run_options)
        self._run = None
        self._start(seed, 0)
        m = self._run.meta
        self.n_depots = m["n_depots"]
        self.possible_agents = [agent_name(v) for v in range(m["n_vehicles"])]
        self.agents = []
        self._index = {a: v for v, a in enumerate(self.possible_agents)}
        self._obs_space = self._observation_space(self._run.dtype, m)
        self._act_space = spaces.Discrete(self.n_depots)

    @staticmethod
    def _observation_space(dtype, m):
        fields = {}
        for name in OBS_FIELDS:
            base, shape = dtype.fields[name][0].base, dtype.fields[name][0].shape
            if name == "action_mask" or name == "depot_in_view":
                fields[name] = spaces.Box(0, 1, shape, base)
            elif base.kind == "f":
                fields[name] = spaces.Box(-np.inf, np.inf, shape, base)
            else:
                fields[name] = spaces.Box(0, np.iinfo(base).max, shape, base)
        return spaces.Dict(fields)

    def _start(self, seed, first_episode):
        if self._run is not None:
            self._run.close()
        self._run = None
        self._run = Run(worlds=1, seed=seed, first_episode=first_episode, **self._world)
        self._seed = seed
        self._pending = None
        self._fresh = True
        self._episode = None
        self._episode_done = False
        self._last = np.zeros(self._run.meta["n_vehicles"], dtype=self._run.dtype)

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return self._act_space

    # -- the episode --------------------------------------------------------

    def reset(self, seed=None, options=None):
        if seed is not None and not (self._fresh and seed == self._seed):
            self._start(seed, 0)
        elif not self._fresh and not self._episode_done:
            # Mid-episode: the daemon starts again at the next episode.
            self._start(self._seed, self._episode + 1)
        elif not self._fresh and self._pending is None:
            raise SkyfleetError("every episode of this env is played (episodes=...); make a new env")
        self._fresh = False
        self._episode_done = False
        if self._pending is not None:
            records, self._pending = self._pending, None
        else:
            records, _ = self._run.receive()
        if records is None:
            raise SkyfleetError("every episode of this env is played (episodes=...); make a new env")
        self._episode = int(records["episode"][0])
        self._last[:] = 0
        obs, _, infos = self._take(records)
        return obs, infos

    def _take(self, records):
        """The dicts for a batch of the current episode."""
        if self.copy:
            records = records.copy()
        self._records = records
        names = self.possible_agents
        vehicles = records["vehicle"]
        rows = vehicles.tolist()
        decisions = records["decision"].tolist()
        times = records["time"].tolist()
        rewards_of = records["prev_reward"].tolist()
        columns = [(name, records[name]) for name in OBS_FIELDS]
        obs, rewards, infos = {}, {}, {}
        order = []
        for i, v in enumerate(rows):
            a = names[v]
            order.append(a)
            obs[a] = {name: col[i, ...] for name, col in columns}
            # A vehicle's first decision has no previous one to pay.
            rewards[a] = rewards_of[i] if decisions[i] else 0.0
            infos[a] = {"deciding": True, "decision": decisions[i], "time": times[i]}
        self._last[vehicles] = records
        if self.every_vehicle:
            if len(rows) < len(names):
                idle = np.setdiff1d(np.arange(len(names)), vehicles)
                stale = self._last[idle]
                stale["action_mask"] = 0
                columns = [(name, stale[name]) for name in OBS_FIELDS]
                for i, v in enumerate(idle.tolist()):
                    a = names[v]
                    obs[a] = {name: col[i, ...] for name, col in columns}
                    rewards[a] = 0.0
                    infos[a] = {"deciding": False}
            self.agents = list(names)
        else:
            self.agents = list(order)
        self._order = order
        self._deciding = dict(zip(order, range(len(order))))
        return obs, rewards, infos

    def _refuse(self, actions, records):
        """The ActionError for a step whose actions do not match the deciders."""
        t = int(records["time"][0])
        for a in actions:
            if a not in self._deciding and not (self.every_vehicle and a in self._index):
                return ActionError(f"{a!r} is not deciding at t = {t} (deciding: {sorted(self._deciding)})")
        for a in self._order:
            if a not in actions:
                return ActionError(f"no action for {a}, which decides at t = {t}")
        return None

    def step(self, actions):
        if self._episode is None or not self.agents:
            raise SkyfleetError("step() needs reset() first (the episode is over or never began)")
        records = self._records
        order = self._order
        if len(actions) != len(order) or not all(a in actions for a in order):
            why = self._refuse(actions, records)
            if why is not None:
                raise why
        chosen = [actions[a] for a in order]
        for a, d in zip(order, chosen):
            if not isinstance(d, (int, np.integer)) or isinstance(d, bool) or not 0 <= d < self.n_depots:
                raise ActionError(f"{a}: action {d!r} is not a depot id in 0..{self.n_depots}")
        depot = np.array(chosen, dtype=np.int64)
        mask = records["action_mask"]
        refused = np.flatnonzero(mask[np.arange(len(order)), depot] == 0)
        if refused.size:
            i = refused[0]
            raise ActionError(f"{order[i]}: depot {depot[i]} is masked (allowed: {np.flatnonzero(mask[i]).tolist()})")
        rec = np.zeros(len(records), dtype=wire.ACTION_DTYPE)
        for name in ("episode", "world", "vehicle", "decision", "policy_version"):
            rec[name] = records[name]
        rec["depot"] = depot
        self._records = None
        self._run.send(rec)
        nxt, ended = self._run.receive()
        mine = ended[ended["episode"] == self._episode] if len(ended) else ended
        if mine.size == 0:
            if nxt is None:
                raise SkyfleetError("env-daemon stopped in the middle of an episode")
            obs, rewards, infos = self._take(nxt)
            done = dict.fromkeys(obs, False)
            return obs, rewards, done, dict(done), infos
        # The episode is over: every vehicle gets what its last decision
        # earned; the next episode's first batch waits for reset().
        self._pending = nxt
        final = self._last.copy()
        final["action_mask"] = 0
        columns = [(name, final[name]) for name in OBS_FIELDS]
        obs, rewards, infos = {}, {}, {}
        figures = {"requests": int(mine["requests"][0]), "delivered": int(mine["delivered"][0]), "fleet_reward": float(mine["fleet_reward"][0])}
        for r in mine:
            v = int(r["vehicle"])
            a = self.possible_agents[v]
            obs[a] = {name: col[v, ...] for name, col in columns}
            rewards[a] = float(r["final_reward"])
            infos[a] = {"deciding": False, "episode": dict(figures, decisions=int(r["decisions"]))}
        self.agents = []
        self._deciding = {}
        self._order = []
        terminations = dict.fromkeys(obs, True)
        truncations = dict.fromkeys(obs, False)
        self._episode_done = True
        return obs, rewards, terminations, truncations, infos

    # -- the rest -----------------------------------------------------------

    @property
    def result(self):
        """The daemon's report once every episode is played (else None)."""
        return self._run.result if self._run else None

    def render(self):
        """The world at its last active timestep as an SVG document (text),
        drawn as `skyfleet snapshot` draws it."""
        if self.render_mode != "svg":
            return None
        state = os.path.join(self._run.snapshot_dir, "world-0.json")
        if not os.path.exists(state):
            raise SkyfleetError("render() before reset(): the world has no state yet")
        out = os.path.join(self._run.tmp, "frame.svg")
        # One drawing process for every frame (`skyfleet snapshot --serve`).
        if self._renderer is None or self._renderer.poll() is not None:
            cmd = [find_binary("skyfleet"), "snapshot", "--serve", *self._run.config_args]
            self._renderer = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            self._renderer.stdin.write(f"{state}\t{out}\n")
            self._renderer.stdin.flush()
            answer = self._renderer.stdout.readline().strip()
        except (BrokenPipeError, OSError):
            answer = ""
        if not answer.startswith("ok "):
            why = answer[len("error "):] if answer.startswith("error ") else self._stop_renderer()
            raise SkyfleetError(f"skyfleet snapshot failed: {why}")
        with open(out) as f:
            return f.read()

    def _stop_renderer(self):
        """Ends the drawing process; returns what it said on stderr."""
        r, self._renderer = getattr(self, "_renderer", None), None
        if r is None:
            return ""
        if r.poll() is None:
            r.stdin.close()
            try:
                r.wait(3)
            except subprocess.TimeoutExpired:
                r.kill()
                r.wait()
        err = r.stderr.read().strip()
        r.stdout.close()
        r.stderr.close()
        return err or f"it exited with status {r.returncode}"

    def close(self):
        self._stop_renderer()
        if "_run" not in self.__dict__:
            return  # __init__ failed before there was a run
        # The env's own views first: a view keeps its sample, and with it
        # the node, alive.
        self._records = self._pending = None
        self._deciding = {}
        self.agents = []
        if self._run is not None:
            self._run.close()
            self._run = None

    def __del__(self):
        self.close()


def parallel_env(**kwargs):
    """One world as a PettingZoo ParallelEnv: see `SkyfleetParallelEnv`."""
    return SkyfleetParallelEnv(**kwargs)
