"""The Python watch of the daemon's heartbeat is Rust's clock, look for look:
the same cases as shm_schemas::run's `a_silence_restarts_with_a_sign_and_after_a_held_watcher`."""

import pytest

from skyfleet import _wire as wire


def test_a_silence_restarts_with_a_sign_and_after_a_held_watcher():
    t0 = 1000.0
    s = wire.Silence(t0)

    def look(ms: int, sign: bool) -> float:
        return s.look(t0 + ms / 1000, sign)

    assert look(200, False) == pytest.approx(0.2)
    assert look(400, True) == 0.0
    assert look(600, False) == pytest.approx(0.2)
    assert look(800, False) == pytest.approx(0.4)
    # The watcher was held for 5 s: its own pause is no silence.
    assert look(5800, False) == 0.0
    assert look(6000, False) == pytest.approx(0.2)


def test_the_bounds_are_the_generated_ones():
    assert wire.WATCHER_HELD_S == wire.WATCHER_HELD_MS / 1000
    assert wire.DAEMON_SILENCE_S > wire.WATCHER_HELD_S
