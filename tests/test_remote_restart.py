"""The server process dies mid-run and comes back on the same port: RemotePolicy reconnects and re-announces
the episode; a server that stays away makes the client give up with a clear error, in bounded time."""
import http.client
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from vla_bench.adapters.remote.client import RemotePolicy, RemotePolicyError
from vla_bench.types import ActionSpec, EpisodeSpec, Observation

# The served policy reports its process id and how many resets it has seen in its one action.
SERVER = r"""
import os, sys
import numpy as np
from vla_bench.policy import BasePolicy
from vla_bench.adapters.remote.server import serve

class PidPolicy(BasePolicy):
    name = "pid"
    resets = 0
    def reset(self, episode, action_spec):
        super().reset(episode, action_spec)
        self.resets += 1
    def act(self, obs):
        a = np.zeros(self.action_spec.dim)
        a[0], a[1], a[2] = os.getpid(), self.resets, obs.step
        return a

serve(PidPolicy(), "127.0.0.1", int(sys.argv[1]))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(port: int, argv: list[str] | None = None) -> subprocess.Popen:
    argv = argv or ["-c", SERVER, str(port)]
    proc = subprocess.Popen([sys.executable, *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server process exited with {proc.returncode}")
        try:
            h = http.client.HTTPConnection("127.0.0.1", port, timeout=1)
            h.request("GET", "/healthz")
            if h.getresponse().status == 200:
                return proc
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("server did not answer /healthz within 30 s")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


SPEC = ActionSpec(dim=4, low=(-1,) * 4, high=(1,) * 4)
EPISODE = EpisodeSpec(suite="toy", split="main", episode_id="ep0", index=0, task="t", subtasks=("t",), seed=0)


def _obs(step):
    return Observation(images={}, proprio=np.zeros(2), instruction="t", step=step)


def test_client_reconnects_after_server_restart():
    port = _free_port()
    first = _start(port)
    second = None
    try:
        policy = RemotePolicy(f"ws://127.0.0.1:{port}", reconnect_timeout=30, timeout=10)
        policy.reset(EPISODE, SPEC)
        a = policy.act(_obs(0))[0]
        assert a[0] == first.pid and a[1] == 1
        _stop(first)  # SIGKILL mid-run: no close frame
        second = _start(port)
        chunk = policy.act(_obs(1))
        assert chunk.shape == (1, 4)  # the new server got our 4-d action spec, not its 7-d default
        a = chunk[0]
        assert a[0] == second.pid  # the reply comes from the new process
        assert a[1] == 1 and a[2] == 1  # it was reset once (the episode was re-announced) and saw step 1
        assert policy.act(_obs(2))[0][2] == 2
    finally:
        _stop(first)
        if second is not None:
            _stop(second)


def test_client_gives_up_when_server_stays_down():
    port = _free_port()
    proc = _start(port)
    try:
        policy = RemotePolicy(f"ws://127.0.0.1:{port}", reconnect_timeout=1.0, timeout=5)
        policy.reset(EPISODE, SPEC)
        policy.act(_obs(0))
    finally:
        _stop(proc)
    t0 = time.monotonic()
    with pytest.raises(RemotePolicyError, match="unreachable"):
        policy.act(_obs(1))
    assert time.monotonic() - t0 < 5


def test_no_server_at_construction_is_a_clear_error():
    t0 = time.monotonic()
    with pytest.raises(RemotePolicyError, match=r"ws://127\.0\.0\.1:\d+ is unreachable"):
        RemotePolicy(f"ws://127.0.0.1:{_free_port()}", connect_timeout=0.5)
    assert time.monotonic() - t0 < 5


def test_serve_command_line_with_policy_args_and_api_key():
    port = _free_port()
    proc = _start(port, ["-m", "vla_bench.adapters.remote.server", "--policy", "random", "--policy-arg",
                         "chunk=3", "--port", str(port), "--api-key", "k3y", "--action-dim", "5",
                         "--metadata", "owner=lab"])
    try:
        with pytest.raises(RemotePolicyError, match="HTTP 401"):
            RemotePolicy(f"ws://127.0.0.1:{port}", connect_timeout=5)
        policy = RemotePolicy(f"ws://127.0.0.1:{port}", api_key="k3y", obs_map="openpi")
        assert policy.server_metadata["owner"] == "lab"
        assert policy.server_metadata["vla_bench"]["policy_config"]["chunk"] == 3
        # no reset sent on purpose: the server falls back to its --action-dim spec
        obs = Observation(images={"a": np.zeros((4, 4, 3), np.uint8), "b": np.zeros((4, 4, 3), np.uint8)},
                          proprio=np.zeros(8), instruction="t")
        chunk = policy.act(obs)
        assert chunk.shape == (3, 5) and np.all(np.abs(chunk) <= 1) and np.ptp(chunk) > 0
    finally:
        _stop(proc)
