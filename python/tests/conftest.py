"""The tests run against skyfleet's binaries in $SKYFLEET_BIN_DIR (the
README's test command points it at cargo's target folder)."""

import json
import os
import subprocess

import pytest

import skyfleet._run as run


@pytest.fixture(scope="session")
def skyfleet_bin():
    return run.find_binary("skyfleet")


@pytest.fixture(scope="session")
def eval_report(skyfleet_bin):
    """`skyfleet eval --json`'s report, cached per arguments."""
    cache = {}

    def get(preset, policy, episodes, seed):
        key = (preset, policy, episodes, seed)
        if key not in cache:
            out = subprocess.run(
                [skyfleet_bin, "eval", "--preset", preset, "--policy", policy, "--episodes", str(episodes), "--seed", str(seed), "--json"],
                capture_output=True, text=True, check=True,
            )
            cache[key] = json.loads(out.stdout)
        return cache[key]

    return get


def figures(report):
    """A report without its timing."""
    return {k: v for k, v in report.items() if k not in ("decisions_per_s", "policy")}


def shm_files():
    """iceoryx2's files: shared memory, and its node and service records."""
    found = set()
    from skyfleet import _private
    for top in ("/dev/shm", _private.runtime_dir()):
        for root, _, files in os.walk(top):
            found |= {os.path.join(root, f) for f in files}
    return found
