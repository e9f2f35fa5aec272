"""Closing, collecting, killing the Python process or the daemon leaves no
process and no shared-memory file behind."""

import gc
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

import skyfleet
from conftest import shm_files


def gone(pid, within=5.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < within:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        # A zombie child of ours counts as gone once reaped elsewhere.
        try:
            if os.waitpid(pid, os.WNOHANG)[0] == pid:
                return True
        except ChildProcessError:
            pass
        time.sleep(0.02)
    return False


def settle(before, within=5.0):
    """iceoryx2's files once they are back to `before` (or what is left)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < within:
        left = shm_files() - before
        if not left:
            return left
        time.sleep(0.05)
    return shm_files() - before


def test_close_leaves_nothing():
    before = shm_files()
    env = skyfleet.parallel_env(preset="train-oneshot", seed=0)
    env.reset()
    pid = env._run.proc.pid
    assert shm_files() - before, "a running env has shared memory"
    env.close()
    assert gone(pid)
    assert settle(before) == set()


def test_garbage_collection_leaves_nothing():
    before = shm_files()
    venv = skyfleet.vector_env(num_worlds=2, preset="train-oneshot", seed=0)
    venv.reset()
    pid = venv._run.proc.pid
    del venv
    gc.collect()
    assert gone(pid)
    assert settle(before) == set()


def test_a_killed_python_process_leaves_nothing():
    before = shm_files()
    script = textwrap.dedent(
        """
        import sys, time, skyfleet
        env = skyfleet.parallel_env(preset="train-oneshot", seed=0)
        obs, _ = env.reset()
        print(env._run.proc.pid, flush=True)
        time.sleep(60)
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=os.environ)
    daemon = int(child.stdout.readline())
    child.kill()
    child.wait()
    assert gone(daemon), "the daemon outlived the Python process"
    assert settle(before) == set()


def test_a_killed_daemon_leaves_nothing_once_the_env_closes():
    before = shm_files()
    env = skyfleet.parallel_env(preset="train-oneshot", seed=0)
    obs, _ = env.reset()
    os.kill(env._run.proc.pid, signal.SIGKILL)
    with pytest.raises(skyfleet.DaemonError):
        for _ in range(1000):
            obs, *_ = env.step({a: skyfleet.greedy(o) for a, o in obs.items()})
    env.close()
    del obs  # our own views keep our node; the dead daemon's part is gone already
    gc.collect()
    assert settle(before) == set()
