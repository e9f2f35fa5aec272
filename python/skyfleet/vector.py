"""`vector_env`: every ready decision of N worlds in one call, as padded
batch arrays, one action array back (the batched form EnvPool offers)."""

from __future__ import annotations

import collections
import os
from typing import Any

import numpy as np

from . import _wire as wire
from ._run import Run, is_integer
from .errors import ActionError, ConfigError, SkyfleetError

OBS_FIELDS = [name for name, _, _ in wire.sections(1, 1, 1)] + [
    "n_vehicles", "n_depots", "n_payloads", "n_communicates", "n_visits", "n_has", "n_assigned_to", "n_depends",
]


class Batch:
    """One call's decisions: row i is vehicle `vehicle[i]` of world
    `world[i]` deciding in episode `episode[i]`.

    `obs[field]` has a leading batch axis; rows of a field past its count
    (`obs["n_payloads"]` for `payload_features`, ...) are zero. Where the
    batch came as one sample (always, unless actions were late) every array
    is a view on shared memory: valid while referenced, at most 8 steps'
    batches at once; copy what you keep longer (or `copy=True`).

    `reward[i]` is what the vehicle's previous decision earned (0 at its
    first decision of an episode); `ended` holds one record per vehicle of
    every episode that ended since the previous batch (`final_reward`: what
    its last decision earned; `requests`, `delivered`, `fleet_reward`: the
    episode's figures).
    """

    def __init__(self, records: np.ndarray, ended: np.ndarray, finished: bool = False) -> None:
        self.finished = finished
        self.records = records
        self.ended = ended
        self.obs = {name: records[name] for name in OBS_FIELDS}
        self.world = records["world"]
        self.vehicle = records["vehicle"]
        self.episode = records["episode"]
        self.decision = records["decision"]
        self.time = records["time"]
        self.reward = records["prev_reward"]
        self.action_mask = records["action_mask"]

    def __len__(self) -> int:
        return len(self.records)

    def copy(self) -> Batch:
        return Batch(self.records.copy(), self.ended.copy(), self.finished)


class VectorEnv:
    """N worlds of one preset or config, played by one env-daemon.

    `shards=2` splits the worlds over two daemon threads (on two cores),
    this process the agent of both: more decisions a second where the
    daemon is the bottleneck, at the price of one copy a step (the two
    shards' samples are joined), so the batch is then not in place.

    `pipeline=True` (two shards unless `shards=` says more) overlaps the
    daemon's work with this process's, as EnvPool's async mode does: a
    batch then holds one shard's ready decisions (its worlds are those
    with `world % shards` equal to the shard), the shards take turns, and
    while this process chooses one shard's actions the daemon steps the
    others on its own threads. Each batch is in place, and every world
    plays the same episodes as without it.

    `reset()` returns the first batch; `step(actions)` takes one depot id a
    row of the last batch and returns the next batch. Worlds go on to
    their next episode by themselves: world w plays episodes w, w + N,
    w + 2N, ... (episode i's seed derives from (seed, i) alone), so each
    world's rows are the same whatever `shards` or `pipeline`. Once `episodes` are played the batch that comes back
    has no rows and `finished` set, its `ended` the last episodes' ends, and
    `result` holds the daemon's report (the figures of `skyfleet eval`).
    """

    def __init__(
        self,
        num_worlds: int = 1,
        *,
        preset: str | None = None,
        config: str | os.PathLike | dict | None = None,
        seed: int = 0,
        episodes: int | None = None,
        daemon: str | None = None,
        copy: bool = False,
        spin_us: int = 0,
        pipeline: bool = False,
        **run_options: Any,
    ) -> None:
        self.num_worlds, self.preset, self.config, self.seed, self.episodes = num_worlds, preset, config, seed, episodes
        self.copy = copy
        self.pipeline = bool(pipeline)
        if self.pipeline:
            shards = run_options.setdefault("shards", 2)
            if not is_integer(shards) or shards < 2:
                raise ConfigError(f"shards = {shards!r} with pipeline=True: allowed integers >= 2 (the shards take turns)")
        self._options = dict(daemon=daemon, spin_us=spin_us, **run_options)
        self._run = None
        self._batch = None
        self._start(seed)

    def _start(self, seed: int) -> None:
        if self._run is not None:
            self._run.close()
            self._run = None
        self.seed = seed
        self._run = Run(preset=self.preset, config=self.config, worlds=self.num_worlds, seed=seed, episodes=self.episodes, **self._options)
        self.meta = self._run.meta
        self.n_depots = self.meta["n_depots"]
        self.n_vehicles = self.meta["n_vehicles"]
        self._fresh = True
        # Pipelined: the shards in the order they are answered; the head is
        # the one whose batch is out (or next to come).
        self._turns = collections.deque(range(self._run.shards)) if self.pipeline else None

    @property
    def result(self) -> dict | None:
        """The daemon's report once every episode is played (else None)."""
        return self._run.result if self._run else None

    def reset(self, seed: int | None = None) -> Batch:
        """Starts the worlds over (at episode 0 of `seed`, or of the seed
        already in use) and returns the first batch."""
        if seed is not None or not self._fresh:
            self._start(self.seed if seed is None else seed)
        self._fresh = False
        return self._next()

    def _next(self) -> Batch:
        if self._turns is None:
            records, ended = self._run.receive()
        else:
            records, ends = None, []
            while records is None and self._turns:
                records, got = self._run.receive(self._turns[0])
                ends.append(got)
                if records is None:
                    self._turns.popleft()  # this shard has played its part
            ended = np.concatenate(ends)
        if records is None:
            self._batch = None
            return Batch(np.empty(0, dtype=self._run.dtype), ended, finished=True)
        if self.copy:
            records = records.copy()
        self._batch = Batch(records, ended)
        return self._batch

    def step(self, actions: np.ndarray, log_prob: np.ndarray | None = None, value: np.ndarray | None = None) -> Batch:
        """Answers every row of the last batch (`actions[i]`: a depot id
        allowed by `action_mask[i]`) and returns the next batch."""
        b = self._batch
        if b is None:
            raise SkyfleetError("step() before reset(), or after the last episode")
        self._fresh = False
        actions = np.asarray(actions)
        if actions.shape != (len(b),) or not np.issubdtype(actions.dtype, np.integer):
            raise ActionError(f"actions must be {len(b)} integers, one a row of the batch; got shape {actions.shape} of {actions.dtype}")
        bad = np.flatnonzero((actions < 0) | (actions >= self.n_depots))
        if bad.size:
            i = bad[0]
            raise ActionError(f"row {i} (world {b.world[i]}, vehicle {b.vehicle[i]}): depot {actions[i]} is not one of the {self.n_depots} depots")
        masked = np.flatnonzero(b.action_mask[np.arange(len(b)), actions] == 0)
        if masked.size:
            i = masked[0]
            allowed = np.flatnonzero(b.action_mask[i]).tolist()
            raise ActionError(f"row {i} (world {b.world[i]}, vehicle {b.vehicle[i]}): depot {actions[i]} is masked; allowed {allowed}")
        rec = np.zeros(len(b), dtype=wire.ACTION_DTYPE)
        for name in ("episode", "world", "vehicle", "decision", "policy_version"):
            rec[name] = b.records[name]
        rec["depot"] = actions
        if log_prob is not None:
            rec["log_prob"] = log_prob
        if value is not None:
            rec["value"] = value
        self._batch = None
        self._run.send(rec)
        if self._turns is not None:
            self._turns.rotate(-1)  # this shard steps while the next is answered
        return self._next()

    def close(self) -> None:
        if "_run" not in self.__dict__:
            return  # __init__ failed before there was a run
        self._batch = None
        if self._run is not None:
            self._run.close()
            self._run = None

    def __enter__(self) -> VectorEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()


def vector_env(num_worlds: int = 1, **kwargs: Any) -> VectorEnv:
    """N worlds in one env: see `VectorEnv`."""
    return VectorEnv(num_worlds, **kwargs)
