"""A greedy policy written against the Python APIs plays exactly as
`skyfleet eval --policy greedy`: the daemon's report is eval's, and the
rewards the env pays add up to each episode's fleet reward."""

import numpy as np
import pytest

import skyfleet
from conftest import figures


@pytest.mark.parametrize("preset,episodes", [("train-oneshot", 12), ("table1-row2", 2)])
def test_greedy_through_parallel_env_is_evals_greedy(preset, episodes, eval_report):
    env = skyfleet.parallel_env(preset=preset, seed=5, episodes=episodes)
    for e in range(episodes):
        obs, _ = env.reset()
        paid = 0.0
        while env.agents:
            obs, rew, term, _, infos = env.step({a: skyfleet.greedy(o) for a, o in obs.items()})
            paid += sum(rew.values())
        episode = next(iter(infos.values()))["episode"]
        assert all(term.values()) and len(term) == len(env.possible_agents)
        assert paid == pytest.approx(episode["fleet_reward"], abs=1e-3)
    assert figures(env.result["report"]) == figures(eval_report(preset, "greedy", episodes, 5))
    env.close()


@pytest.mark.parametrize("shards", [1, 2])
@pytest.mark.parametrize("preset,episodes,worlds", [("train-oneshot", 24, 5), ("table1-row2", 3, 2)])
def test_greedy_through_vector_env_is_evals_greedy(preset, episodes, worlds, shards, eval_report):
    venv = skyfleet.vector_env(num_worlds=worlds, preset=preset, seed=5, episodes=episodes, shards=shards)
    batch = venv.reset()
    ends = []
    while not batch.finished:
        assert set(batch.world.tolist()) <= set(range(worlds))
        ends.append(batch.ended.copy())
        batch = venv.step(skyfleet.greedy_batch(batch.obs))
    ends.append(batch.ended)
    ends = np.concatenate(ends)
    assert len(ends) == episodes * venv.n_vehicles
    assert sorted(set(ends["episode"].tolist())) == list(range(episodes))
    assert figures(venv.result["report"]) == figures(eval_report(preset, "greedy", episodes, 5))
    venv.close()
