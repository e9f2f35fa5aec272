"""One env-daemon run and this process's place in it, as the agent of its
only shard: start the daemon, read `meta`, check it, open the shard's
services, say hello; then receive observation batches and send actions.
Ends the daemon and leaves nothing in shared memory when closed, collected,
or when this process dies (the daemon gets SIGTERM and removes our node).
"""

from __future__ import annotations

import ctypes
import itertools
import json
import os
import secrets
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import weakref
from pathlib import Path

import numpy as np
import iceoryx2 as iox2

from . import _wire as wire
from . import _private
from .errors import ConfigError, DaemonError, SkyfleetError

_runs = itertools.count()
_NO_ENDS = np.zeros(0, dtype=wire.EPISODE_END_DTYPE)
_NO_ENDS.flags.writeable = False
_PR_SET_PDEATHSIG = 1
# The daemon never gives up on the Python side's answer: a Python trainer
# may think for minutes between steps. A dead process is noticed anyway.
_NEVER_MS = 1 << 40


def find_binary(name: str, given: str | None = None) -> str:
    """`given`, $SKYFLEET_<NAME>, $SKYFLEET_BIN_DIR/name, PATH, or next to `skyfleet`."""
    env = os.environ.get("SKYFLEET_" + name.upper().replace("-", "_"))
    for candidate in (given, env):
        if candidate:
            if not (os.path.isfile(candidate) and os.access(candidate, os.X_OK)):
                raise SkyfleetError(f"{name}: {candidate} is not an executable file")
            return str(candidate)
    bin_dir = os.environ.get("SKYFLEET_BIN_DIR")
    if bin_dir and os.access(os.path.join(bin_dir, name), os.X_OK):
        return os.path.join(bin_dir, name)
    found = shutil.which(name)
    if found:
        return found
    cli = shutil.which("skyfleet")
    if cli and os.access(os.path.join(os.path.dirname(cli), name), os.X_OK):
        return os.path.join(os.path.dirname(cli), name)
    raise SkyfleetError(
        f"cannot find {name}: install skyfleet's binaries (cargo install --path . and "
        f"cargo install --path env-daemon), or set SKYFLEET_BIN_DIR to the folder that holds them"
    )


def is_integer(value: object) -> bool:
    """A Python or numpy integer, not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"config value {v!r} is not a number, string, bool or list")


def config_toml(config: dict) -> str:
    """A config dict ({section: {key: value}}) as TOML text."""
    lines = []
    for section, table in config.items():
        if not isinstance(table, dict):
            raise ConfigError(f"config[{section!r}] must be a table (a dict of fields), got {table!r}")
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _pdeathsig():
    # The daemon gets SIGTERM when this process dies, however it dies.
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def _payload(sample, element_bytes=8):
    """The sample's bytes as a ctypes array that keeps the sample borrowed
    for as long as any numpy view of it lives."""
    n = sample.header.number_of_elements
    buf = (ctypes.c_uint8 * (n * element_bytes)).from_address(sample.payload_ptr)
    buf._sample = sample
    return buf


def _keep_result(stream, found):
    for line in stream:
        if line.startswith(b"result "):
            found.append(line)
    stream.close()


def _end(proc, files, tmp):
    """Stops the daemon (SIGINT, then SIGKILL after the launchers' grace)
    and removes the run's temporary files; safe to call twice."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(wire.STOP_GRACE_MS / 1000)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for f in files:
        f.close()
    shutil.rmtree(tmp, ignore_errors=True)


class Run:
    """A started env-daemon and the ports this process uses as its agent."""

    def __init__(
        self,
        *,
        preset=None,
        config=None,
        worlds=1,
        seed=0,
        episodes=None,
        first_episode=0,
        daemon=None,
        render=False,
        hello_timeout_s=30.0,
        daemon_timeout_s=60.0,
        spin_us=0,
        daemon_spin_us=0,
        busy_poll=False,
        shards=1,
    ):
        if preset is not None and config is not None:
            raise ConfigError("give preset= or config=, not both")
        if preset is not None and (not isinstance(preset, str) or not preset):
            raise ConfigError(f"preset = {preset!r}: give a preset's name (skyfleet show-config lists them)")

        for name, value, low in (("num_worlds", worlds, 1), ("seed", seed, 0), ("first_episode", first_episode, 0)):
            if not is_integer(value) or value < low:
                raise ConfigError(f"{name} = {value!r} is out of range: allowed integers >= {low}")
        if not is_integer(shards) or not 1 <= shards <= min(worlds, wire.MAX_SHARDS):
            raise ConfigError(f"shards = {shards!r} is out of range: allowed 1..={min(worlds, wire.MAX_SHARDS)} (at most one a world)")
        self.shards = int(shards)
        if worlds > wire.MAX_WORLDS:
            raise ConfigError(f"num_worlds = {worlds} is out of range: allowed 1..={wire.MAX_WORLDS}")
        if seed >= 1 << 64:
            raise ConfigError(f"seed = {seed} is out of range: allowed 0..2**64")
        last = (1 << 64) - 1
        if first_episode >= last:
            raise ConfigError(f"first_episode = {first_episode} is out of range: allowed 0..2**64-1")
        if episodes is not None and (not is_integer(episodes) or not 1 <= episodes <= last - first_episode):
            raise ConfigError(
                f"episodes = {episodes!r} is out of range: allowed integers 1..={last - first_episode}, or None (no end)"
            )
        self.daemon_timeout_s = daemon_timeout_s
        for name, value in (("spin_us", spin_us), ("daemon_spin_us", daemon_spin_us)):
            if not is_integer(value) or not 0 <= value <= wire.MAX_SPIN_US:
                raise ConfigError(f"{name} = {value!r} is out of range: allowed integers 0..={wire.MAX_SPIN_US}")
        self.spin_s = spin_us / 1e6
        self.daemon_spin_us = int(daemon_spin_us)
        self.run_id = f"py{os.getpid()}-{next(_runs)}-{os.urandom(3).hex()}"
        self.daemon_path = find_binary("env-daemon", daemon)
        # Everything that can be refused is refused before anything is made.
        config_text = None
        if isinstance(config, dict):
            config_text = config_toml(config)
        elif config is not None and not os.path.isfile(config):
            raise ConfigError(f"config file {config} does not exist")
        self.tmp = tempfile.mkdtemp(prefix="skyfleet-py-")
        try:
            self._launch(config, config_text, preset, worlds, seed, episodes, first_episode, render, hello_timeout_s, busy_poll)
        except BaseException:
            self.close()
            raise

    def _launch(self, config, config_text, preset, worlds, seed, episodes, first_episode, render, hello_timeout_s, busy_poll):
        """Starts the daemon and joins its run (self.tmp exists; close() on failure removes it)."""
        if config is not None:
            path = config
            if config_text is not None:
                path = os.path.join(self.tmp, "config.toml")
                Path(path).write_text(config_text)
            self.config_args = ["--config", str(path)]
        else:
            self.config_args = ["--preset", preset or "table1-row2"]
        args = [self.daemon_path, "--run-id", self.run_id, "--batched"] + self.config_args
        if busy_poll:
            args.append("--busy-poll")
        if self.daemon_spin_us:
            args += ["--spin-us", str(self.daemon_spin_us)]
        self.snapshot_dir = None
        if render:
            self.snapshot_dir = os.path.join(self.tmp, "states")
            os.mkdir(self.snapshot_dir)
            args += ["--snapshot-dir", self.snapshot_dir]
        args += [
            "--envs", str(worlds), "--workers", str(self.shards), "--threads", str(self.shards), "--seed", str(seed),
            "--episodes", str(episodes if episodes is not None else (1 << 64) - 1 - first_episode),
            "--first-episode", str(first_episode),
            "--policy-name", "python", "--action-timeout-ms", str(_NEVER_MS),
            "--hello-timeout-ms", str(int(hello_timeout_s * 1000)),
        ]
        self.err = tempfile.TemporaryFile(dir=self.tmp)
        # SIGTERM on our death only from the main thread: the kernel sends it
        # when the forking *thread* ends. Either way the daemon stops when
        # it sees our node die.
        on_death = _pdeathsig if threading.current_thread() is threading.main_thread() else None
        # The run's secret: the daemon refuses a hello without it (docs/protocol.md).
        self.token = secrets.token_hex(16)
        env = dict(os.environ, **{wire.RUN_TOKEN_ENV: self.token})
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self.err, stdin=subprocess.DEVNULL, preexec_fn=on_death, env=env)
        # stdout carries a progress line an episode and the final result:
        # read as it comes (a file would grow without end), keep the result.
        self._result_line = []
        self._reader = threading.Thread(target=_keep_result, args=(self.proc.stdout, self._result_line), daemon=True)
        self._reader.start()
        self._finalizer = weakref.finalize(self, _end, self.proc, (self.err,), self.tmp)
        self.finished = False
        self.result = None
        self._join()

    # -- joining ------------------------------------------------------------

    def _daemon_failed(self, doing):
        """The error for a daemon that exited: its own words from stderr."""
        code = self.proc.wait()
        self.err.seek(0)
        words = self.err.read().decode(errors="replace").strip()
        lines = [line.removeprefix("env-daemon: ") for line in words.splitlines() if line.strip()]
        if code < 0:
            # Killed: whatever it said before (a notice) is not why.
            try:
                why = f"killed by {signal.Signals(-code).name}"
            except ValueError:
                why = f"killed by signal {-code}"
        else:
            why = lines[-1] if lines else f"exit status {code}"
        kind = ConfigError if code == 2 else DaemonError
        return kind(f"env-daemon {doing}: {why}")

    def _check_daemon(self, doing):
        if self.proc.poll() is not None:
            raise self._daemon_failed(doing)

    def _join(self):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Fatal)
        self.node = _private.node(wire.AGENT_NODE.format(run=self.run_id, shard=0))
        deadline = time.monotonic() + wire.HELLO_TIMEOUT_MS / 1000
        while True:
            self._check_daemon("stopped before publishing the run's metadata")
            try:
                meta_service = self._pubsub(wire.META_SERVICE.format(run=self.run_id), ctypes.c_uint8)
                break
            except iox2.PublishSubscribeOpenError:  # not made yet
                if time.monotonic() > deadline:
                    raise DaemonError(
                        f"env-daemon published no metadata for run {self.run_id} "
                        f"within {wire.HELLO_TIMEOUT_MS / 1000:.0f} s"
                    ) from None
                time.sleep(0.005)
        meta_sub = meta_service.subscriber_builder().create()
        while True:
            sample = meta_sub.receive()
            if sample is not None:
                self.meta = json.loads(bytes(_payload(sample, 1)))
                sample.delete()
                break
            self._check_daemon("stopped before its metadata arrived")
            if time.monotonic() > deadline:
                raise DaemonError("the run's metadata never arrived")
            time.sleep(0.002)
        m = self.meta
        if m["schema_version"] != wire.SCHEMA_VERSION or m["layout_hash"] != wire.LAYOUT_HASH:
            raise DaemonError(
                f"env-daemon speaks schema {m['schema_version']} / layout hash {m['layout_hash']:#018x}; "
                f"this package speaks {wire.SCHEMA_VERSION} / {wire.LAYOUT_HASH:#018x}: install matching versions"
            )
        if not m.get("batched"):
            raise DaemonError("env-daemon did not start a batched run (too old a daemon?)")
        self.dtype = wire.block_dtype(m["cap_vehicles"], m["cap_depots"], m["cap_payloads"], m["obs_words"])
        # The daemon beats every 0.2 s; silence means hung or stopped.
        heartbeat = self._pubsub(wire.HEARTBEAT_SERVICE.format(run=self.run_id), ctypes.c_uint64)
        self._heartbeat_sub = heartbeat.subscriber_builder().create()
        self._silence = wire.Silence(time.monotonic())
        self._services = [meta_service, heartbeat]
        self._meta_sub = meta_sub
        self._shards = [_Shard(self, s, self.node if s == 0 else None) for s in range(self.shards)]
        self._expect = list(self._shards)

    def _pubsub(self, name, element, node=None):
        return (node or self.node).service_builder(iox2.ServiceName.new(name)).publish_subscribe(iox2.Slice[element]).open()

    def _event(self, name, node=None):
        return (node or self.node).service_builder(iox2.ServiceName.new(name)).event().open()

    # -- playing ------------------------------------------------------------

    def receive(self, shard=None):
        """The next observation batch (a record array, in place on shared
        memory where one sample came) and the episode ends sent before it;
        None once every episode is played. With `shard`, that shard's next
        batch alone (None once it has stopped); the others keep stepping."""
        expect = self._expect if shard is None else [self._shards[shard]]
        samples = []
        for sh in expect:
            samples += self._wait(sh)
        ends = self._ends()
        if not samples:
            if all(sh.stopped for sh in expect):
                if shard is None or all(sh.stopped for sh in self._shards):
                    self._finish()
                return None, ends
            raise DaemonError("env-daemon answered a step with no observations")
        if len(samples) == 1:
            batch = np.frombuffer(_payload(samples[0]), dtype=self.dtype)
            # The daemon's memory is mapped read-only here: a write would crash.
            batch.flags.writeable = False
        else:
            batch = np.concatenate([np.frombuffer(_payload(s), dtype=self.dtype) for s in samples])
            for s in samples:
                s.delete()
        return batch, ends

    def _wait(self, shard):
        """Every batch `shard` has sent, waiting for the first (or its stop)."""
        waited_since = time.monotonic()
        samples = []
        while True:
            try:
                got = shard.obs_sub.receive()
            except iox2.ReceiveError as e:
                raise SkyfleetError(
                    f"cannot take another observation batch ({e}): more than {wire.BATCHED_OBS_BORROWED} steps' "
                    f"observations are still referenced; copy what you keep (np.copy), "
                    f"or make the env with copy=True; this step's answer is lost, so reset() "
                    f"the env before playing on"
                ) from None
            if got is not None:
                samples.append(got)
                continue
            if samples or shard.stopped:
                return samples
            if self.spin_s and time.monotonic() - waited_since < self.spin_s:
                continue
            for event in shard.listener.timed_wait(iox2.Duration.from_millis(20)):
                if event.id.as_value == wire.EVENT_STOP:
                    shard.stopped = True
            if shard.obs_sub.has_samples():
                continue
            if shard.stopped:
                return samples
            if self.proc.poll() is not None:
                raise self._daemon_failed("stopped")
            self._check_heartbeat()
            if time.monotonic() - waited_since > self.daemon_timeout_s:
                raise DaemonError(
                    f"env-daemon (pid {self.proc.pid}) sent nothing for {self.daemon_timeout_s:.0f} s: hung or stopped"
                )

    def _check_heartbeat(self):
        """The daemon's silence by the clock every skyfleet process watches
        with (`wire.Silence`), so a pause of this process (a long step) is
        not taken for the daemon's."""
        beat = False
        while True:
            sample = self._heartbeat_sub.receive()
            if sample is None:
                break
            sample.delete()
            beat = True
        quiet = self._silence.look(time.monotonic(), beat)
        if quiet > wire.DAEMON_SILENCE_S:
            raise DaemonError(
                f"env-daemon (pid {self.proc.pid}) is alive but has not beaten for {quiet:.1f} s: hung or stopped"
            )

    def _ends(self):
        chunks = []
        for shard in self._shards:
            while True:
                s = shard.outcomes_sub.receive()
                if s is None:
                    break
                chunks.append(bytes(_payload(s)))
                s.delete()
        if not chunks:
            return _NO_ENDS
        return np.frombuffer(b"".join(chunks), dtype=wire.EPISODE_END_DTYPE)

    def send(self, records):
        """`records` (an ACTION_DTYPE array) to the shards of their worlds,
        one actions sample each."""
        if self.shards == 1:
            parts = [(self._shards[0], records)]
        else:
            of = records["world"] % self.shards
            parts = [(sh, records[of == sh.index]) for sh in self._shards]
            parts = [(sh, r) for sh, r in parts if len(r)]
        for shard, part in parts:
            n = len(part)
            out = shard.actions_pub.loan_slice_uninit(n * wire.ACTION_WORDS)
            ctypes.memmove(out.payload_ptr, part.tobytes(), n * wire.ACTION_DTYPE.itemsize)
            out.assume_init().send()
            shard.notifier.notify_with_custom_event_id(iox2.EventId.new(wire.EVENT_ACTIONS_READY))
        # A daemon that died is noticed by the wait for its answer.
        self._expect = [sh for sh, _ in parts]

    def _finish(self):
        code = self.proc.wait()
        if code != 0:
            raise self._daemon_failed("stopped at the end of the run")
        self._reader.join(5)
        if self._result_line:
            self.result = json.loads(self._result_line[-1][len(b"result "):])
        self.finished = True

    def close(self):
        """Ends the daemon, drops every port and removes what is left."""
        if "_finalizer" in self.__dict__:
            self._finalizer()
        elif "tmp" in self.__dict__:
            shutil.rmtree(self.tmp, ignore_errors=True)  # refused before the daemon started
        for shard in self.__dict__.pop("_shards", []):
            shard.close()
        self._expect = []
        for name in ("_meta_sub", "_heartbeat_sub"):
            port = self.__dict__.pop(name, None)
            if port is not None:
                port.delete()
        self.__dict__.pop("_services", None)
        node = self.__dict__.pop("node", None)
        if node is not None:
            node.try_cleanup_dead_nodes()


class _Shard:
    """This process as the agent of one shard: its node (the daemon watches
    it by name), its four services' ports, its hello."""

    def __init__(self, run, index, node):
        self.index = index
        self.stopped = False
        self.node = node or _private.node(wire.AGENT_NODE.format(run=run.run_id, shard=index))
        names = dict(run=run.run_id, shard=index)
        obs = run._pubsub(wire.OBS_SERVICE.format(**names), ctypes.c_uint64, self.node)
        actions = run._pubsub(wire.ACTIONS_SERVICE.format(**names), ctypes.c_uint64, self.node)
        outcomes = run._pubsub(wire.OUTCOMES_SERVICE.format(**names), ctypes.c_uint64, self.node)
        obs_ready = run._event(wire.OBS_READY_EVENT.format(**names), self.node)
        actions_ready = run._event(wire.ACTIONS_READY_EVENT.format(**names), self.node)
        self.services = [obs, actions, outcomes, obs_ready, actions_ready]
        self.obs_sub = obs.subscriber_builder().create()
        self.outcomes_sub = outcomes.subscriber_builder().create()
        max_records = run.meta["worlds"] * run.meta["n_vehicles"]
        self.actions_pub = actions.publisher_builder().initial_max_slice_len(wire.ACTION_WORDS * max_records).create()
        self.listener = obs_ready.listener_builder().create()
        self.notifier = actions_ready.notifier_builder().create()
        hello = json.dumps(
            {"run_id": run.run_id, "shard": index, "schema_version": wire.SCHEMA_VERSION,
             "layout_hash": wire.LAYOUT_HASH, "pid": os.getpid(), "agent": "skyfleet python env",
             "token": run.token}
        ).encode()
        self.hello_pub = run._pubsub(wire.HELLO_SERVICE.format(run=run.run_id), ctypes.c_uint8, self.node).publisher_builder().initial_max_slice_len(4096).create()
        out = self.hello_pub.loan_slice_uninit(len(hello))
        ctypes.memmove(out.payload_ptr, hello, len(hello))
        out.assume_init().send()

    def close(self):
        for name in ("hello_pub", "obs_sub", "outcomes_sub", "actions_pub", "listener", "notifier"):
            port = self.__dict__.pop(name, None)
            if port is not None:
                port.delete()
        self.services = []
        self.node = None
