"""Errors a Python user understands: named, never a hang."""

import os
import signal
import tempfile
import time

import numpy as np
import pytest

import skyfleet


def test_a_bad_preset_names_it():
    with pytest.raises(skyfleet.ConfigError, match="no-such-preset"):
        skyfleet.parallel_env(preset="no-such-preset")


def test_a_bad_config_field_names_the_field_and_its_range():
    with pytest.raises(skyfleet.ConfigError, match=r"world\.depots.*1\.\.=1024"):
        skyfleet.vector_env(num_worlds=2, config={"world": {"depots": 0}})


def test_bad_arguments_name_the_argument():
    with pytest.raises(skyfleet.ConfigError, match="num_worlds"):
        skyfleet.vector_env(num_worlds=0, preset="train-oneshot")
    with pytest.raises(skyfleet.ConfigError, match="episodes"):
        skyfleet.parallel_env(preset="train-oneshot", episodes=0)
    with pytest.raises(skyfleet.ConfigError, match="shards = 1 with pipeline=True"):
        skyfleet.vector_env(num_worlds=4, preset="train-oneshot", pipeline=True, shards=1)
    with pytest.raises(skyfleet.ConfigError, match="shards = 3 is out of range: allowed 1..=2"):
        skyfleet.vector_env(num_worlds=2, preset="train-oneshot", pipeline=True, shards=3)
    with pytest.raises(skyfleet.ConfigError, match="shards = True is out of range"):
        skyfleet.vector_env(num_worlds=2, preset="train-oneshot", shards=True)
    with pytest.raises(skyfleet.ConfigError, match="episodes = True is out of range"):
        skyfleet.vector_env(num_worlds=2, preset="train-oneshot", episodes=True)
    with pytest.raises(skyfleet.ConfigError, match="episodes = 18446744073709551616 is out of range"):
        skyfleet.vector_env(num_worlds=2, preset="train-oneshot", episodes=2**64)
    with pytest.raises(skyfleet.ConfigError, match="preset = ''"):
        skyfleet.vector_env(num_worlds=2, preset="")
    with pytest.raises(ValueError, match="render_mode"):
        skyfleet.parallel_env(preset="train-oneshot", render_mode="human")


def test_actions_outside_the_mask_or_for_idle_vehicles_are_refused():
    env = skyfleet.parallel_env(preset="train-oneshot", seed=0, every_vehicle=False)
    obs, _ = env.reset()
    good = {a: skyfleet.greedy(o) for a, o in obs.items()}
    a0 = next(iter(obs))
    masked = np.flatnonzero(obs[a0]["action_mask"] == 0)
    if masked.size:
        with pytest.raises(skyfleet.ActionError, match="masked"):
            env.step({**good, a0: int(masked[0])})
    with pytest.raises(skyfleet.ActionError, match="not a depot id"):
        env.step({**good, a0: env.n_depots})
    with pytest.raises(skyfleet.ActionError, match="no action for"):
        env.step({a: d for a, d in good.items() if a != a0})
    # Play until some vehicle is not deciding, then act for it.
    while set(env.agents) == set(env.possible_agents):
        obs, *_ = env.step({a: skyfleet.greedy(o) for a, o in obs.items()})
    idle = next(a for a in env.possible_agents if a not in env.agents)
    with pytest.raises(skyfleet.ActionError, match="not deciding"):
        env.step({**{a: skyfleet.greedy(o) for a, o in obs.items()}, idle: 0})
    # Refused steps changed nothing: the env plays on.
    env.step({a: skyfleet.greedy(o) for a, o in obs.items()})
    env.close()


def test_the_whole_fleet_form_ignores_idle_vehicles_actions():
    """The default form: every vehicle in every dict; a vehicle that is not
    deciding has an all-zero mask and whatever it is given is ignored."""
    env = skyfleet.parallel_env(preset="train-oneshot", seed=0)
    obs, infos = env.reset()
    seen_idle = False
    while env.agents:
        assert env.agents == env.possible_agents and set(obs) == set(env.agents)
        idle = [a for a in env.agents if not infos[a]["deciding"]]
        for a in idle:
            assert not obs[a]["action_mask"].any()
            assert obs[a]["action_mask"].dtype == np.int8
        acts = {a: (skyfleet.greedy(o) if infos[a]["deciding"] else 0) for a, o in obs.items()}
        if idle and not seen_idle:
            # A decider's action is still required.
            deciding = next(a for a in env.agents if infos[a]["deciding"])
            with pytest.raises(skyfleet.ActionError, match="no action for"):
                env.step({a: d for a, d in acts.items() if a != deciding})
        seen_idle |= bool(idle)
        obs, _, _, _, infos = env.step(acts)
    assert seen_idle
    env.close()


def test_vector_env_refuses_bad_action_arrays():
    venv = skyfleet.vector_env(num_worlds=3, preset="train-oneshot", seed=0)
    b = venv.reset()
    with pytest.raises(skyfleet.ActionError, match=f"{len(b)} integers"):
        venv.step(np.zeros(len(b) + 1, dtype=int))
    bad = skyfleet.greedy_batch(b.obs)
    bad[0] = -1
    with pytest.raises(skyfleet.ActionError, match="row 0"):
        venv.step(bad)
    venv.step(skyfleet.greedy_batch(b.obs))
    venv.close()


def test_a_killed_daemon_is_an_error_not_a_hang():
    env = skyfleet.parallel_env(preset="train-oneshot", seed=0)
    obs, _ = env.reset()
    os.kill(env._run.proc.pid, signal.SIGKILL)
    t0 = time.monotonic()
    # The reason is the signal, not whatever the daemon said before it.
    with pytest.raises(skyfleet.DaemonError, match="env-daemon stopped: killed by SIGKILL"):
        for _ in range(1000):
            obs, *_ = env.step({a: skyfleet.greedy(o) for a, o in obs.items()})
    assert time.monotonic() - t0 < 5
    env.close()


def test_a_stopped_daemon_is_an_error_not_a_hang():
    venv = skyfleet.vector_env(num_worlds=2, preset="train-oneshot", seed=0)
    b = venv.reset()
    os.kill(venv._run.proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        with pytest.raises(skyfleet.DaemonError, match="has not beaten"):
            for _ in range(1000):
                b = venv.step(skyfleet.greedy_batch(b.obs))
        assert time.monotonic() - t0 < 10
    finally:
        os.kill(venv._run.proc.pid, signal.SIGCONT)
        venv.close()


def test_numpy_integers_are_arguments_and_refusals_leave_no_folder(monkeypatch, tmp_path):
    venv = skyfleet.vector_env(num_worlds=np.int64(2), preset="train-oneshot", shards=np.int64(2), episodes=np.int64(2))
    b = venv.reset()
    while not b.finished:
        b = venv.step(skyfleet.greedy_batch(b.obs))
    venv.close()
    skyfleet.vector_env(num_worlds=2, preset="train-oneshot", shards=np.int64(2), pipeline=True).close()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(skyfleet.ConfigError, match="does not exist"):
        skyfleet.vector_env(num_worlds=2, config="/nonexistent.toml")
    with pytest.raises(skyfleet.ConfigError):
        skyfleet.vector_env(num_worlds=2, config={"world": {"depots": object()}})
    with pytest.raises(skyfleet.ConfigError, match="depots"):
        skyfleet.vector_env(num_worlds=2, config={"world": {"depots": 0}})  # refused by the daemon
    monkeypatch.setenv("SKYFLEET_BIN_DIR", "/nonexistent")
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(skyfleet.SkyfleetError, match="cannot find env-daemon"):
        skyfleet.vector_env(num_worlds=2, preset="train-oneshot")
    assert list(tmp_path.iterdir()) == []


def test_observations_are_read_only_views():
    """The daemon's memory is mapped read-only: a write is refused by numpy
    (it would crash the process), and a copy is writable."""
    venv = skyfleet.vector_env(num_worlds=2, preset="train-oneshot", seed=0, pipeline=True)
    b = venv.reset()
    with pytest.raises(ValueError, match="read-only"):
        b.obs["vehicle_features"] *= 2.0
    mine = b.copy()
    mine.obs["vehicle_features"] *= 2.0
    venv.close()
    env = skyfleet.parallel_env(preset="train-oneshot", seed=0)
    obs, _ = env.reset()
    with pytest.raises(ValueError, match="read-only"):
        next(iter(obs.values()))["depot_features"][0] = 1.0
    env.close()
