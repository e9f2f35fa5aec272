"""PettingZoo's own tests as a user runs them (the parallel API test, the
AEC API test on the converted env, the seed test), the deciding-vehicles
convention, seeding."""

import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from pettingzoo.utils.conversions import parallel_to_aec

import skyfleet


@pytest.mark.parametrize("preset", ["train-oneshot", "table1-row2"])
def test_pettingzoos_parallel_api_test_passes_with_the_defaults(preset):
    env = skyfleet.parallel_env(preset=preset, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=1000)
    env.close()


@pytest.mark.parametrize("preset", ["train-oneshot", "table1-row2"])
def test_pettingzoos_aec_api_test_passes_on_the_converted_env(preset):
    env = parallel_to_aec(skyfleet.parallel_env(preset=preset, seed=0))
    api_test(env, num_cycles=1000)
    env.close()


def test_pettingzoos_seed_test_passes_with_masked_actions_taken_as_fallbacks():
    made = []

    def make(**options):
        made.append(skyfleet.parallel_env(preset="train-oneshot", **options))
        return made[-1]

    # The test samples actions without the mask: refused by default ...
    with pytest.raises(skyfleet.ActionError, match="masked"):
        parallel_seed_test(make, num_cycles=500)
    # ... and taken as the daemon takes a bad depot with masked_action="fallback".
    parallel_seed_test(lambda: make(masked_action="fallback"), num_cycles=500)
    for env in made:
        env.close()


def test_masked_actions_taken_as_fallbacks_are_counted_and_played_as_the_daemons_fallback():
    """Every decision given a masked depot: each is refused, counted in the
    episode's figures and marked on the vehicle's next observation, and the
    run plays the daemon's fallback (its report counts them refused)."""
    env = skyfleet.parallel_env(preset="train-oneshot", seed=2, episodes=1, masked_action="fallback")
    obs, infos = env.reset()
    sent = marked = 0
    while env.agents:
        acts = {}
        for a, o in obs.items():
            if infos[a].get("masked"):
                marked += 1
            hidden = np.flatnonzero(o["action_mask"] == 0)
            allowed = np.flatnonzero(o["action_mask"])
            if infos[a]["deciding"] and hidden.size:
                acts[a] = int(hidden[0])
                sent += 1
            else:
                acts[a] = int(allowed[0]) if allowed.size else 0
        obs, _, term, _, infos = env.step(acts)
    marked += sum(1 for i in infos.values() if i.get("masked"))
    figures = next(iter(infos.values()))["episode"]
    assert sent > 0 and figures["masked_actions"] == sent
    assert 0 < marked <= sent
    assert env.result["rejected"]["bad_depot"] == sent
    env.close()


def test_observations_may_be_kept_past_the_daemons_samples():
    """parallel_env copies each block as it arrives: an observation kept
    for many steps (past the 8 samples a reader may hold) stays as it was,
    and none can be written."""
    env = skyfleet.parallel_env(preset="table1-row2", seed=4)
    obs, infos = env.reset()
    kept = [(o, {k: np.array(v) for k, v in o.items()}) for o in obs.values()]
    for _ in range(40):
        obs, _, _, _, infos = env.step({a: skyfleet.greedy(o) for a, o in obs.items()})
        kept += [(o, {k: np.array(v) for k, v in o.items()}) for a, o in obs.items() if infos[a]["deciding"]]
    assert len(kept) > 40
    assert all(same(dict(o), snapshot) for o, snapshot in kept)
    with pytest.raises(ValueError, match="read-only"):
        kept[-1][0]["vehicle_features"][0, 0] = 1.0
    env.close()


@pytest.mark.parametrize("preset", ["train-oneshot", "table1-row2"])
def test_only_deciding_vehicles_are_in_the_dicts(preset):
    env = skyfleet.parallel_env(preset=preset, seed=1, every_vehicle=False)
    space = env.observation_space(env.possible_agents[0])
    obs, infos = env.reset()
    steps, seen_fewer = 0, False
    while env.agents and steps < 300:
        assert set(obs) == set(env.agents) == set(infos)
        seen_fewer |= len(env.agents) < len(env.possible_agents)
        for a, o in obs.items():
            assert space.contains(o), a
            assert o["action_mask"].any()
            assert infos[a]["deciding"] and isinstance(infos[a]["time"], int)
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
    env = skyfleet.parallel_env(preset="train-oneshot", every_vehicle=False)
    first = play(env, 7, 3, 0)
    again = play(env, 7, 3, 0)
    env.close()
    other = skyfleet.parallel_env(preset="train-oneshot", seed=3, every_vehicle=False)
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
