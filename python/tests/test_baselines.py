"""A greedy policy written against the Python APIs plays exactly as
`skyfleet eval --policy greedy`: the daemon's report is eval's, and the
rewards the env pays add up to each episode's fleet reward."""

import time

import numpy as np
import pytest

import skyfleet
import skyfleet._run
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


def test_episode_ends_are_read_after_the_daemon_has_gone(monkeypatch, eval_report):
    """A reader slower than the daemon's exit: every read waits 50 ms, so
    the last episodes' ends (sent just before STOP) are read after the
    daemon's process has ended, and none is lost."""
    exited_at_read = []
    receive = skyfleet._run.Run.receive

    def slow_receive(run):
        time.sleep(0.05)
        exited_at_read.append(run.proc.poll() is not None)
        return receive(run)

    monkeypatch.setattr(skyfleet._run.Run, "receive", slow_receive)
    episodes, worlds = 4, 2
    venv = skyfleet.vector_env(num_worlds=worlds, preset="train-oneshot", seed=5, episodes=episodes)
    batch = venv.reset()
    ends = []
    while not batch.finished:
        ends.append(batch.ended.copy())
        batch = venv.step(skyfleet.greedy_batch(batch.obs))
    ends.append(batch.ended)
    ends = np.concatenate(ends)
    assert exited_at_read[-1], "the daemon had not ended before the last read"
    assert len(ends) == episodes * venv.n_vehicles
    assert sorted(set(ends["episode"].tolist())) == list(range(episodes))
    assert figures(venv.result["report"]) == figures(eval_report("train-oneshot", "greedy", episodes, 5))
    venv.close()
