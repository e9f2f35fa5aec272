"""`parallel_env`: one world as a PettingZoo ParallelEnv. Agents are the
fleet's vehicles; a step is an active timestep of the world."""

from __future__ import annotations

import ctypes
import os
import subprocess
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from . import _wire as wire
from ._run import Run, find_binary, is_integer
from .errors import ActionError, ConfigError, SkyfleetError
from .vector import OBS_FIELDS


# A depot id no world has: the daemon answers it with the vehicle's fallback.
NO_DEPOT = 0xFFFF_FFFF


def _answer_words() -> list[tuple[slice, slice]]:
    """Where an action record's copied fields (episode ... decision,
    policy_version) lie in the observation header and in the record, as
    runs of u32 words: an answer is built with a copy or two."""
    header = {name: (fmt, at) for name, fmt, at in wire.HEADER}
    runs: list[list[int]] = []
    for name, fmt, at in wire.ACTION_RECORD:
        if name not in ("episode", "world", "vehicle", "decision", "policy_version"):
            continue
        src_fmt, src = header[name]
        assert src_fmt == fmt and src % 4 == 0 and at % 4 == 0
        words = np.dtype(fmt).itemsize // 4
        if runs and runs[-1][0] + runs[-1][2] == src // 4 and runs[-1][1] + runs[-1][2] == at // 4:
            runs[-1][2] += words
        else:
            runs.append([src // 4, at // 4, words])
    return [(slice(a, a + n), slice(b, b + n)) for a, b, n in runs]


_ANSWER_WORDS = _answer_words()
_DEPOT_WORD = next(at // 4 for name, _, at in wire.ACTION_RECORD if name == "depot")


def agent_name(vehicle: int) -> str:
    return f"vehicle_{vehicle}"


MASKED_ACTIONS = ("raise", "fallback")


class SkyfleetParallelEnv(ParallelEnv):
    """One skyfleet world, its episodes one after another.

    By default (`every_vehicle=True`) the whole fleet is in `agents` and in
    every dict, as PettingZoo's tests and tools that need a fixed agent set
    expect: a vehicle that is not deciding at this active timestep sees its
    last observation with an all-zero `action_mask`, `infos[a]["deciding"]`
    is False, and its action is ignored. `every_vehicle=False` keeps only
    the vehicles that decide at this active timestep (RLlib's multi-agent
    convention: a vehicle in flight leaves the dicts and comes back when it
    lands). Either way `reward` is what the vehicle's previous decision
    earned, paid with its next observation, and at the episode's end every
    vehicle gets what its last decision earned, with `terminations` True.

    An action outside the vehicle's `action_mask` raises `ActionError`
    (`masked_action="raise"`, the default). `masked_action="fallback"`
    takes it as the daemon takes a plugged-in agent's bad depot: refused,
    the vehicle's fallback played (its nearest depot, its own where it is at
    one), and counted: `infos[a]["masked"]` is True on the refused vehicle's
    next observation and the episode's figures (`infos[a]["episode"]`) count
    `masked_actions`.

    Observations are dicts of numpy arrays padded to the run's capacities
    (the counts `n_vehicles`, `n_payloads`, `n_communicates`, ... say how
    many rows are meaningful). Each is read-only and the env's own: the
    daemon's block is copied once (a few KiB) as it arrives, so the
    shared-memory sample goes straight back and an observation may be kept
    as long as you like (`copy` is accepted for older callers and changes
    nothing).

    `spin_us`: how long the env polls for the daemon's answer before it
    sleeps on the daemon's event, and `daemon_spin_us` how long the daemon
    polls for the env's actions (one world's step takes the daemon a few
    microseconds, a sleep and wake-up several tens: docs/PERFORMANCE.md);
    0 sleeps at once.
    """

    metadata = {"name": "skyfleet_v0", "render_modes": ["svg"], "is_parallelizable": True}

    def __init__(
        self,
        preset: str | None = None,
        config: str | os.PathLike | dict | None = None,
        seed: int = 0,
        episodes: int | None = None,
        render_mode: str | None = None,
        every_vehicle: bool = True,
        masked_action: str = "raise",
        copy: bool = False,
        daemon: str | None = None,
        spin_us: int = 300,
        daemon_spin_us: int = 200,
        **run_options: Any,
    ) -> None:
        if render_mode not in (None, "svg"):
            raise ValueError(f"render_mode = {render_mode!r}: allowed None or 'svg'")
        if masked_action not in MASKED_ACTIONS:
            raise ConfigError(f"masked_action = {masked_action!r}: allowed {' or '.join(map(repr, MASKED_ACTIONS))}")
        self.render_mode = render_mode
        self._renderer: subprocess.Popen | None = None
        self.every_vehicle = bool(every_vehicle)
        self.masked_action = masked_action
        self._world = dict(preset=preset, config=config, episodes=episodes, daemon=daemon, spin_us=spin_us, render=render_mode == "svg", daemon_spin_us=daemon_spin_us, **run_options)
        self._run: Run | None = None
        self._start(seed, 0)
        m = self._run.meta
        self.n_depots = m["n_depots"]
        self.possible_agents = [agent_name(v) for v in range(m["n_vehicles"])]
        self.agents = []
        self._index = {a: v for v, a in enumerate(self.possible_agents)}
        self._obs_space = self._observation_space(self._run.dtype, m)
        self._act_space = spaces.Discrete(self.n_depots)

    @staticmethod
    def _observation_space(dtype: np.dtype, m: dict) -> spaces.Dict:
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

    def _start(self, seed: int, first_episode: int) -> None:
        if self._run is not None:
            self._run.close()
        self._run = None
        self._run = Run(worlds=1, seed=seed, first_episode=first_episode, **self._world)
        self._seed = seed
        self._pending = None
        self._fresh = True
        self._episode = None
        self._episode_done = False
        dtype = self._run.dtype
        mask = dtype.fields["action_mask"][0]
        self._no_mask = np.zeros(mask.shape, mask.base)
        self._no_mask.flags.writeable = False
        self._pool_left = 0
        self._reset_episode()

    def _reset_episode(self) -> None:
        # What each vehicle sees while it does not decide, and at the
        # episode's end: its last observation with an all-zero mask (a zero
        # block before its first decision).
        blank = np.zeros(1, dtype=self._run.dtype)
        blank.flags.writeable = False
        idle = {name: blank[name][0, ...] for name in OBS_FIELDS}
        idle["action_mask"] = self._no_mask
        self._idle_obs: list[dict] = [idle] * self._run.meta["n_vehicles"]
        self._masked_count = 0
        self._masked_vehicles: set[int] = set()

    # Blocks are copied into pools of this many rows, never written again.
    POOL_ROWS = 1024

    def _own(self, records: np.ndarray) -> np.ndarray:
        """The batch copied into the env's own read-only memory."""
        n = len(records)
        if self._pool_left < n:
            rows = max(self.POOL_ROWS, n)
            self._pool = np.empty((rows, self._run.dtype.itemsize // 8), np.uint64)
            view = self._pool.view(self._run.dtype).reshape(rows)
            view.flags.writeable = False
            self._pool_view = view
            self._pool_words = self._pool.view(np.uint32)
            self._pool_columns = [(name, view[name]) for name in OBS_FIELDS]
            self._pool_left = rows
        at = len(self._pool) - self._pool_left
        # One sample's batch: its buffer read as words, without a dtype view.
        base = records.base
        raw = np.frombuffer(base, np.uint64) if isinstance(base, ctypes.Array) else records.view(np.uint64)
        self._pool[at : at + n] = raw.reshape(n, -1)
        self._pool_left -= n
        self._pool_at = at
        return self._pool_view[at : at + n]

    # One space object for every agent, every call (what PettingZoo's tests
    # check); kept on the env, not in an lru_cache that would keep the env alive.
    def observation_space(self, agent: str) -> spaces.Dict:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    # -- the episode --------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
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
        self._reset_episode()
        obs, _, infos = self._take(records)
        return obs, infos

    def _take(self, records: np.ndarray) -> tuple[dict, dict, dict]:
        """The dicts for a batch of the current episode."""
        records = self._records = self._own(records)
        at = self._pool_at
        names = self.possible_agents
        rows = records["vehicle"].tolist()
        decisions = records["decision"].tolist()
        times = records["time"].tolist()
        rewards_of = records["prev_reward"].tolist()
        obs, rewards, infos = {}, {}, {}
        order = []
        masked = self._masked_vehicles
        for i, v in enumerate(rows):
            a = names[v]
            order.append(a)
            o = obs[a] = {name: col[at + i, ...] for name, col in self._pool_columns}
            self._idle_obs[v] = dict(o, action_mask=self._no_mask)
            # A vehicle's first decision has no previous one to pay.
            rewards[a] = rewards_of[i] if decisions[i] else 0.0
            infos[a] = {"deciding": True, "decision": decisions[i], "time": times[i]}
            if masked and v in masked:
                infos[a]["masked"] = True
                masked.discard(v)
        if self.every_vehicle:
            if len(rows) < len(names):
                for v, a in enumerate(names):
                    if a not in obs:
                        obs[a] = self._idle_obs[v]
                        rewards[a] = 0.0
                        infos[a] = {"deciding": False}
            self.agents = names[:]
        else:
            self.agents = order[:]
        self._order = order
        return obs, rewards, infos

    def _refuse(self, actions: dict, records: np.ndarray) -> ActionError | None:
        """The ActionError for a step whose actions do not match the deciders."""
        t = int(records["time"][0])
        deciding = set(self._order)
        for a in actions:
            if a not in deciding and not (self.every_vehicle and a in self._index):
                return ActionError(f"{a!r} is not deciding at t = {t} (deciding: {sorted(deciding)})")
        for a in self._order:
            if a not in actions:
                return ActionError(f"no action for {a}, which decides at t = {t}")
        return None

    def _depots(self, actions: dict, records: np.ndarray) -> list[int]:
        """The deciders' depots, checked; a masked one refused or (fallback) replaced."""
        order = self._order
        if not (len(actions) == (len(self.possible_agents) if self.every_vehicle else len(order)) and all(a in actions for a in order)):
            why = self._refuse(actions, records)
            if why is not None:
                raise why
        chosen = [actions[a] for a in order]
        mask = records["action_mask"]
        refused = []
        for i, d in enumerate(chosen):
            if not is_integer(d) or not 0 <= d < self.n_depots:
                raise ActionError(f"{order[i]}: action {d!r} is not a depot id in 0..{self.n_depots}")
            if not mask[i, d]:
                refused.append(i)
        if refused:
            if self.masked_action == "raise":
                i = refused[0]
                raise ActionError(f"{order[i]}: depot {chosen[i]} is masked (allowed: {np.flatnonzero(mask[i]).tolist()})")
            # No depot of the world: the daemon refuses it, counts it and
            # plays the fallback (docs/protocol.md, "The action record").
            for i in refused:
                chosen[i] = NO_DEPOT
                self._masked_vehicles.add(int(records["vehicle"][i]))
            self._masked_count += len(refused)
        return chosen

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        if self._episode is None or not self.agents:
            raise SkyfleetError("step() needs reset() first (the episode is over or never began)")
        records = self._records
        depot = self._depots(actions, records)
        n = len(records)
        answer = np.zeros((n, wire.ACTION_RECORD_BYTES // 4), np.uint32)
        header = self._pool_words[self._pool_at : self._pool_at + n]
        for src, dst in _ANSWER_WORDS:
            answer[:, dst] = header[:, src]
        answer[:, _DEPOT_WORD] = depot
        self._records = None
        self._run.send(answer.view(wire.ACTION_DTYPE).reshape(n))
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
        obs, rewards, infos = {}, {}, {}
        figures = {
            "requests": int(mine["requests"][0]),
            "delivered": int(mine["delivered"][0]),
            "fleet_reward": float(mine["fleet_reward"][0]),
            "masked_actions": self._masked_count,
        }
        for r in mine:
            v = int(r["vehicle"])
            a = self.possible_agents[v]
            obs[a] = self._idle_obs[v]
            rewards[a] = float(r["final_reward"])
            infos[a] = {"deciding": False, "episode": dict(figures, decisions=int(r["decisions"]))}
            if v in self._masked_vehicles:
                infos[a]["masked"] = True
        self.agents = []
        self._order = []
        terminations = dict.fromkeys(obs, True)
        truncations = dict.fromkeys(obs, False)
        self._episode_done = True
        return obs, rewards, terminations, truncations, infos

    # -- the rest -----------------------------------------------------------

    @property
    def result(self) -> dict | None:
        """The daemon's report once every episode is played (else None)."""
        return self._run.result if self._run else None

    def render(self) -> str | None:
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

    def _stop_renderer(self) -> str:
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

    def close(self) -> None:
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

    def __del__(self) -> None:
        self.close()


def parallel_env(**kwargs: Any) -> SkyfleetParallelEnv:
    """One world as a PettingZoo ParallelEnv: see `SkyfleetParallelEnv`."""
    return SkyfleetParallelEnv(**kwargs)
