"""Our policy server driven by openpi-client's WebsocketClientPolicy, by our RemotePolicy and by raw sockets."""
import http.client
import re
import time

import numpy as np
import pytest
import websockets.sync.client as ws_client

from vla_bench.adapters.remote import protocol as P
from vla_bench.adapters.remote.client import _LEGACY, RemotePolicy, RemotePolicyError
from vla_bench.adapters.remote.server import PolicyServer
from vla_bench.policy import BasePolicy
from vla_bench.episode import Job, run_episode
from vla_bench.testing import ToyExpert, ToySuite
from vla_bench.types import ActionSpec, EpisodeSpec, Observation
from vla_bench.suite import EnvConfig

try:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
except ImportError:  # pragma: no cover
    WebsocketClientPolicy = None

pytestmark = pytest.mark.filterwarnings(  # openpi-client calls websockets' connect() the pre-15.1 way
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
needs_openpi = pytest.mark.skipif(WebsocketClientPolicy is None, reason="openpi-client is not installed "
                                  "(pip install --no-deps openpi-client==0.1.2)")


class ProbePolicy(BasePolicy):
    """Answers a 3-step chunk whose first row reports what it saw: step, prompt length, resets so far,
    mean of the first image, proprio sum, action-spec dim. ``boom`` in the prompt raises; ``sleep`` waits."""

    name = "probe"

    def __init__(self):
        self.resets = 0
        self.episodes = []
        self.specs = []

    def reset(self, episode, action_spec):
        super().reset(episode, action_spec)
        self.resets += 1
        self.calls = 0  # per-episode state: each connection's session has its own
        self.episodes.append(episode.episode_id)  # (lists made in __init__: shared by all sessions)
        self.specs.append(action_spec)

    def act(self, obs):
        if "boom" in obs.instruction:
            raise RuntimeError("probe exploded on purpose")
        if "nan" in obs.instruction:
            return np.full(self.action_spec.dim, np.nan)
        if "sleep" in obs.instruction:
            time.sleep(1.0)
        dim = self.action_spec.dim
        first = next(iter(obs.images.values())) if obs.images else np.zeros(1)
        row = np.zeros(dim)
        row[:6] = [obs.step, len(obs.instruction), self.resets, first.mean(), np.sum(obs.proprio), dim][:dim]
        if dim > 6:
            row[6] = self.calls
        self.calls += 1
        return np.stack([row, row + 1, row + 2])


def _openpi_obs(prompt="pick up the bowl", value=3):
    img = np.full((224, 224, 3), value, np.uint8)
    return {"observation/image": img, "observation/wrist_image": img, "observation/state": np.arange(8.0),
            "prompt": prompt}


@pytest.fixture
def server():
    policy = ProbePolicy()
    srv = PolicyServer(policy, port=0, metadata={"model": "probe"}).start()
    srv.probe = policy
    yield srv
    srv.stop()


@needs_openpi
def test_openpi_client_drives_our_server(server):
    client = WebsocketClientPolicy(server.url)
    meta = client.get_server_metadata()
    assert meta["model"] == "probe" and meta["vla_bench"]["episode_control"] is True
    out = client.infer(_openpi_obs())
    actions = out["actions"]
    assert actions.shape == (3, 7) and actions.dtype == np.float64
    step, plen, resets, img_mean, psum, dim = actions[0, :6]
    assert (plen, resets, img_mean, psum, dim) == (len("pick up the bowl"), 1, 3.0, 28.0, 7)
    assert out["server_timing"]["infer_ms"] >= 0 and "prev_total_ms" not in out["server_timing"]
    out = client.infer({**_openpi_obs(), "reset": True})
    # a reset starts a new session: a fresh copy of the per-episode state, reset once
    assert out["actions"][0, 2] == 1 and out["actions"][0, 6] == 0 and "prev_total_ms" in out["server_timing"]
    assert server.probe.episodes[-1].startswith("c")  # synthetic episode for a plain openpi client


@needs_openpi
def test_policy_error_reaches_only_that_client(server):
    good, bad = WebsocketClientPolicy(server.url), WebsocketClientPolicy(server.url)
    good.infer(_openpi_obs())
    with pytest.raises(RuntimeError, match="probe exploded on purpose"):
        bad.infer(_openpi_obs("boom"))
    with pytest.raises(Exception):  # the server closed it with 1011
        bad.infer(_openpi_obs())
    assert good.infer(_openpi_obs())["actions"].shape == (3, 7)


def _raw(url, headers=None):
    conn = ws_client.connect(url, compression=None, max_size=None, additional_headers=headers, proxy=None,
                             **_LEGACY)
    meta = P.unpackb(conn.recv(timeout=5))
    return conn, meta


@pytest.mark.parametrize("frame, match", [
    (b"\xc1garbage", "not valid msgpack"),
    ("a text frame", "text frame"),
    (P.packb([1, 2, 3]), "must be a msgpack map"),
    (P.packb({"observation/image": np.zeros((3, 3), np.uint8), "prompt": "x"}), "uint8 \\(H, W, 3\\)"),
    (P.packb({**_openpi_obs(), "observation/state": np.zeros((2, 2))}), "1-D vector"),
])
def test_bad_frames_get_error_text_and_close_1011(server, frame, match):
    bystander, _ = _raw(server.url)
    conn, _ = _raw(server.url)
    conn.send(frame)
    reply = conn.recv(timeout=5)
    assert isinstance(reply, str) and re.search(match, reply)
    with pytest.raises(Exception):
        conn.recv(timeout=5)
    assert conn.close_code == 1011
    bystander.send(P.packb(_openpi_obs()))
    assert P.unpackb(bystander.recv(timeout=5))["actions"].shape == (3, 7)
    bystander.close()


@needs_openpi
def test_invalid_action_from_policy_is_reported(server):
    client = WebsocketClientPolicy(server.url)
    with pytest.raises(RuntimeError, match="ActionError: policy returned NaN"):
        client.infer(_openpi_obs("nan please"))


def test_action_spec_travels_in_episode_start(server):
    conn, _ = _raw(server.url)
    spec = ActionSpec(dim=3, low=(-1,) * 3, high=(1,) * 3)
    conn.send(P.packb({P.CTRL: "episode_start", "action_spec": P.action_spec_to_dict(spec)}))
    assert P.unpackb(conn.recv(timeout=5)) == {P.ACK: "episode_start"}
    conn.send(P.packb(_openpi_obs()))  # ProbePolicy writes 6 values: fine for dim 3 (it truncates its row)
    assert P.unpackb(conn.recv(timeout=5))["actions"].shape == (3, 3)
    conn.send(P.packb({P.CTRL: "episode_start", "action_spec": {"dim": 2, "low": [0], "high": [1]}}))
    assert "bad action_spec" in conn.recv(timeout=5)
    conn.close()


def test_healthz_and_api_key():
    srv = PolicyServer(ProbePolicy(), port=0, api_key="s3cret").start()
    try:
        h = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
        h.request("GET", "/healthz")
        r = h.getresponse()
        assert r.status == 200 and r.read().startswith(b"OK")
        with pytest.raises(RemotePolicyError, match="HTTP 401"):
            RemotePolicy(srv.url, connect_timeout=5)
        with pytest.raises(RemotePolicyError, match="HTTP 401"):
            RemotePolicy(srv.url, api_key="wrong", connect_timeout=5)
        if WebsocketClientPolicy is not None:
            with pytest.raises(Exception, match="401"):
                WebsocketClientPolicy(srv.url, api_key="wrong")
            assert WebsocketClientPolicy(srv.url, api_key="s3cret").infer(_openpi_obs())["actions"].shape == (3, 7)
        policy = RemotePolicy(srv.url, api_key="s3cret", connect_timeout=5)
        assert policy.config()["api_key"] == "<set>"
        obs = Observation(images={"cam": np.zeros((8, 8, 3), np.uint8)}, proprio=np.ones(2), instruction="hi")
        assert policy.act(obs).shape == (3, 7)
    finally:
        srv.stop()


def _episode(eid="ep7", task="stack"):
    return EpisodeSpec(suite="toy", split="main", episode_id=eid, index=7, task=task, subtasks=(task,), seed=1,
                       instructions=(task,))


def test_our_client_native_layout_and_episode_control(server):
    policy = RemotePolicy(server.url, actions_per_call=2, image_size=16)
    assert policy.server_metadata["model"] == "probe"
    spec = ActionSpec(dim=6, low=(-1,) * 6, high=(1,) * 6)
    policy.reset(_episode(), spec)
    assert server.probe.episodes == ["ep7"] and server.probe.specs[-1] == spec
    obs = Observation(images={"front": np.full((64, 32, 3), 200, np.uint8)}, proprio=np.array([1.0, 2.0]),
                      instruction="stack", step=4, state={"scene": np.zeros(3)})
    actions = policy.act(obs)
    assert actions.shape == (2, 6)
    step, plen, resets, img_mean, psum, dim = actions[0]
    assert (step, plen, resets, psum, dim) == (4, 5, 1, 3.0, 6)
    assert 0 < img_mean < 200  # resized with black padding to 16x16: the bars lower the mean
    assert policy.last_server_timing["infer_ms"] >= 0
    policy.reset(_episode("ep8"), spec)
    assert server.probe.episodes == ["ep7", "ep8"]
    policy.close()


def test_openpi_layout_from_our_client_with_explicit_map(server):
    policy = RemotePolicy(server.url, obs_map={"observation/image": "images/@wrist", "prompt": "instruction",
                                               "observation/state": "proprio"})
    policy.reset(_episode(), P.LIBERO_ACTION_SPEC)
    obs = Observation(images={"agentview": np.zeros((8, 8, 3), np.uint8),
                              "robot0_eye_in_hand": np.full((8, 8, 3), 50, np.uint8)},
                      proprio=np.ones(8), instruction="abc")
    row = policy.act(obs)[0]
    assert row[3] == 50 and row[4] == 8 and row[1] == 3


def test_interleaved_clients_keep_their_own_sessions(server):
    a, b = RemotePolicy(server.url), RemotePolicy(server.url)
    spec = ActionSpec(dim=7, low=(-1,) * 7, high=(1,) * 7)
    a.reset(_episode("A"), spec)
    b.reset(_episode("B"), spec)
    obs = Observation(images={}, proprio=np.zeros(1), instruction="x")
    seen = [(name, p.act(obs)[0, 6]) for name, p in (("a", a), ("b", b), ("a", a), ("a", a), ("b", b))]
    assert seen == [("a", 0), ("b", 0), ("a", 1), ("a", 2), ("b", 1)]  # no client resets another's episode
    assert server.probe.episodes == ["A", "B"]


@needs_openpi
def test_two_openpi_clients_see_their_own_state(server):
    one, two = WebsocketClientPolicy(server.url), WebsocketClientPolicy(server.url)
    calls = [(k, c.infer(_openpi_obs())["actions"][0, 6]) for k, c in
             (("one", one), ("two", two), ("one", one), ("two", two), ("two", two), ("one", one))]
    assert calls == [("one", 0), ("two", 0), ("one", 1), ("two", 1), ("two", 2), ("one", 2)]


def test_timeout_raises_a_clear_error_then_recovers(server):
    policy = RemotePolicy(server.url, timeout=0.3)
    obs = Observation(images={}, proprio=np.zeros(1), instruction="sleep please")
    t0 = time.monotonic()
    with pytest.raises(RemotePolicyError, match="no reply .* within 0.3 s"):
        policy.act(obs)
    assert time.monotonic() - t0 < 0.9
    time.sleep(1.0)  # policy calls are serial: let the slow one finish on the server
    obs.instruction = "quick"
    assert policy.act(obs).shape == (3, 7)  # a fresh connection, not the late reply


def test_runner_evaluates_a_privileged_expert_over_the_wire():
    srv = PolicyServer(ToyExpert(chunk=2), port=0).start()
    try:
        policy = RemotePolicy(srv.url)
        assert policy.privileged is True and policy.cameras == ()
        suite = ToySuite(num_episodes=2)
        env = suite.make_env(EnvConfig(cameras=policy.cameras, privileged=True))
        job = Job(suite="toy", suite_options={}, policy="remote", policy_options={},
                  reset_policy_each_subtask=True)
        for spec in suite.episodes("main"):
            result = run_episode(env, policy, spec, job)
            assert result.error is None and result.success and result.subtasks_completed == 3
    finally:
        srv.stop()
