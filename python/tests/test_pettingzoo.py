"""PettingZoo's own API test, the deciding-vehicles convention, seeding."""

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import skyfleet


@pytest.mark.parametrize("preset", ["train-oneshot", "table1-row2"])
def test_pettingzoos_parallel_api_test_passes(preset):
    env = skyfleet.parallel_env(preset=preset, seed=0, every_vehicle=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=1000)
    env.close()


@pytest.mark.parametrize("preset", ["train-oneshot", "table1-row2"])
def test_only_deciding_vehicles_are_in_the_dicts(preset):
    env = skyfleet.parallel_env(preset=preset, seed=1)
    space = env.observation_space(env.possible_agents[0])
    obs, infos = env.reset()
    steps, seen_fewer = 0, False
    while env.agents and steps < 300:
        assert set(obs) == set(env.agents) == set(infos)
        seen_fewer |= len(env.agents) < len(env.possible_agents)
        for a, o in obs.items():
            assert space.contains(o), a
            assert o["action_mask"].any()
            t = infos[a]["time"]
        obs, rew, term, trunc, infos = env.step({a: skyfleet.greedy(o) for a, o in obs.items()})
        assert set(rew) == set(term) == set(trunc) == set(obs)
        steps += 1
    assert seen_fewer, "some active timestep should have fewer deciders than vehicles"
    env.close()


def play(env, seed, episodes, rng_seed):
    """Every observation (copied), reward and end of `episodes` episodes,
    with seeded random allowed actions."""
    rng = np.random.default_rng(rng_seed)
    trace = []
    obs, _ = env.reset(seed=seed)
    for e in range(episodes):
        if e:
            obs, _ = env.reset()
        while env.agents:
            acts = {a: int(rng.choice(np.flatnonzero(o["action_mask"]))) for a, o in sorted(obs.items())}
            trace.append({a: {k: np.array(v) for k, v in o.items()} for a, o in obs.items()})
            obs, rew, term, _, infos = env.step(acts)
            trace.append((sorted(rew.items()), sorted(term.items())))
    return trace


def same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def test_the_same_seed_gives_the_same_episodes():
    env = skyfleet.parallel_env(preset="train-oneshot")
    first = play(env, 7, 3, 0)
    again = play(env, 7, 3, 0)
    env.close()
    other = skyfleet.parallel_env(preset="train-oneshot", seed=3)
    fresh = play(other, 7, 3, 0)
    different = play(other, 8, 3, 0)
    other.close()
    assert len(first) == len(again) == len(fresh)
    assert all(same(x, y) for x, y in zip(first, again))
    assert all(same(x, y) for x, y in zip(first, fresh))
    assert not all(same(x, y) for x, y in zip(first, different))


def test_render_draws_the_world_as_svg():
    env = skyfleet.parallel_env(preset="train-oneshot", seed=0, render_mode="svg")
    obs, _ = env.reset()
    svg = env.render()
    assert svg.lstrip().startswith("<svg") or svg.lstrip().startswith("<?xml")
    assert "episode 0" in svg
    # Every frame is drawn by the one `skyfleet snapshot --serve` process.
    drawer = env._renderer.pid
    frames = [svg]
    for _ in range(5):
        obs, *_ = env.step({a: skyfleet.greedy(o) for a, o in obs.items()})
        frames.append(env.render())
    assert env._renderer.pid == drawer
    assert len(set(frames)) > 1, "the world moved between frames"
    env.close()
    assert env._renderer is None
