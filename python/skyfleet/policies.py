"""The baselines as numpy functions of observations, exactly the Rust
ones (docs/protocol.md): a Python policy to compare with, and to test by."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ._schema import NORM_CAPACITY


def greedy_batch(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """`world::baselines::Greedy` for every row of a batch's `obs`: the
    nearest depot whose queue holds a payload the vehicle can carry, else
    the nearest depot out of view, else the nearest depot; squared distances
    in f64 on the f32 coordinates, ties to the lower depot id."""
    vf = obs["vehicle_features"]
    n = len(vf)
    x = vf[:, 0, 2].astype(np.float64)[:, None]
    y = vf[:, 0, 3].astype(np.float64)[:, None]
    cap = np.rint(vf[:, 0, 4].astype(np.float64) * NORM_CAPACITY)
    depots = obs["depot_features"]
    dx = depots[:, :, 0].astype(np.float64) - x
    dy = depots[:, :, 1].astype(np.float64) - y
    d2 = dx * dx + dy * dy
    has = obs["has"]
    p, d = has[:, :, 0].astype(np.int64), has[:, :, 1].astype(np.int64)
    n_payloads = np.asarray(obs["n_payloads"]).reshape(n, 1)
    valid = (np.arange(has.shape[1])[None, :] < np.asarray(obs["n_has"]).reshape(n, 1)) & (p < n_payloads)
    size = np.rint(np.take_along_axis(obs["payload_features"][:, :, 3], np.minimum(p, obs["payload_features"].shape[1] - 1), axis=1).astype(np.float64) * NORM_CAPACITY)
    ok = valid & (size <= cap[:, None])
    carriable = np.zeros(d2.shape, dtype=bool)
    rows = np.broadcast_to(np.arange(n)[:, None], ok.shape)
    carriable[rows[ok], d[ok]] = True
    out_of_view = np.asarray(obs["depot_in_view"]) == 0
    keep = np.where(carriable.any(1)[:, None], carriable, np.where(out_of_view.any(1)[:, None], out_of_view, True))
    return np.argmin(np.where(keep, d2, np.inf), axis=1)


def greedy(observation: Mapping[str, np.ndarray]) -> int:
    """`greedy_batch` for one observation dict (of `parallel_env`)."""
    return int(greedy_batch({k: np.asarray(v)[None] for k, v in observation.items()})[0])


def random_batch(obs: Mapping[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """A uniformly drawn allowed depot for every row (numpy's `rng`)."""
    mask = np.asarray(obs["action_mask"], dtype=bool)
    u = rng.random(mask.shape)
    return np.argmax(np.where(mask, u, -1.0), axis=1)
