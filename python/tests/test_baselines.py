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
    for _ in range(episodes):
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


@pytest.mark.parametrize("shards,pipeline", [(1, False), (2, False), (2, True)])
@pytest.mark.parametrize("preset,episodes,worlds", [("train-oneshot", 24, 5), ("table1-row2", 3, 2)])
def test_greedy_through_vector_env_is_evals_greedy(preset, episodes, worlds, shards, pipeline, eval_report):
    venv = skyfleet.vector_env(num_worlds=worlds, preset=preset, seed=5, episodes=episodes, shards=shards, pipeline=pipeline)
    batch = venv.reset()
    ends, turns = [], []
    while not batch.finished:
        assert set(batch.world.tolist()) <= set(range(worlds))
        if pipeline:
            # One shard's worlds a batch, the shards taking turns.
            of = set((batch.world % shards).tolist())
            assert len(of) == 1
            turns.append(of.pop())
        ends.append(batch.ended.copy())
        batch = venv.step(skyfleet.greedy_batch(batch.obs))
    ends.append(batch.ended)
    ends = np.concatenate(ends)
    assert len(ends) == episodes * venv.n_vehicles
    assert sorted(set(ends["episode"].tolist())) == list(range(episodes))
    assert figures(venv.result["report"]) == figures(eval_report(preset, "greedy", episodes, 5))
    if pipeline:
        both = turns[: 2 * min(turns.count(0), turns.count(1))]
        assert both and both == [0, 1] * (len(both) // 2)
    venv.close()


@pytest.mark.parametrize("pipeline", [False, True])
def test_more_shards_than_iceoryx2s_default_node_count(pipeline, eval_report):
    """24 shards, each with its own agent node: past iceoryx2's default of
    20 nodes a service, which the run's services raise."""
    venv = skyfleet.vector_env(num_worlds=24, preset="train-oneshot", seed=5, episodes=30, shards=24, pipeline=pipeline)
    batch = venv.reset()
    while not batch.finished:
        batch = venv.step(skyfleet.greedy_batch(batch.obs))
    assert figures(venv.result["report"]) == figures(eval_report("train-oneshot", "greedy", 30, 5))
    venv.close()


def test_each_worlds_rows_are_the_same_whatever_the_shards_or_pipeline():
    """World w plays episodes w, w + N, ... on any number of daemon threads:
    its rows, the rewards they are paid and its episode ends come in the
    same order, only batched differently (an end may come with another
    shard's batch)."""

    def rows_of_each_world(**kw):
        venv = skyfleet.vector_env(num_worlds=5, preset="train-oneshot", seed=3, episodes=17, **kw)
        rows, ends = {}, {}
        batch = venv.reset()
        while True:
            for end in batch.ended:
                ends.setdefault(int(end["world"]), []).append((int(end["episode"]), int(end["vehicle"]), float(end["final_reward"])))
            if batch.finished:
                break
            actions = skyfleet.greedy_batch(batch.obs)
            for i, w in enumerate(batch.world.tolist()):
                rows.setdefault(w, []).append(
                    (int(batch.episode[i]), int(batch.vehicle[i]), int(batch.decision[i]), int(batch.time[i]), float(batch.reward[i]), int(actions[i]))
                )
            batch = venv.step(actions)
        venv.close()
        return rows, ends

    one = rows_of_each_world(shards=1)
    assert sorted(one[0]) == sorted(one[1]) == list(range(5))
    assert sorted({r[0] for r in one[0][2]}) == [2, 7, 12]
    for kw in (dict(shards=2), dict(pipeline=True), dict(shards=3, pipeline=True)):
        assert rows_of_each_world(**kw) == one, kw


@pytest.mark.parametrize("episodes,worlds", [(4, 2), (2, 4)])
def test_episode_ends_are_read_after_the_daemon_has_gone(monkeypatch, eval_report, episodes, worlds):
    """A reader slower than the daemon's exit: every read waits 50 ms, so
    the last episodes' ends (sent just before STOP) are read after the
    daemon's process has ended, and none is lost. With 2 episodes on 4
    worlds both ends are the first the stream carries (the daemon's empty
    first sample is what lets the reader map the stream in time)."""
    exited_at_read = []
    receive = skyfleet._run.Run.receive

    def slow_receive(run, *args):
        time.sleep(0.05)
        exited_at_read.append(run.proc.poll() is not None)
        return receive(run, *args)

    monkeypatch.setattr(skyfleet._run.Run, "receive", slow_receive)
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
