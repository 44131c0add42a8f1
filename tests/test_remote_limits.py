"""The server's limits: frame size, one-line errors without server paths, a hung policy on /healthz."""
import http.client
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from vla_bench.adapters.remote import protocol as P
from vla_bench.adapters.remote.server import PolicyServer
from vla_bench.policy import BasePolicy


class Slow(BasePolicy):
    def act(self, obs):
        if "hang" in obs.instruction:
            time.sleep(3.0)
        return np.zeros(7)


@pytest.fixture
def srv():
    s = PolicyServer(Slow(), port=0, max_frame_mb=1, hung_after=0.5).start()
    yield s
    s.stop()


def test_an_oversized_frame_closes_only_that_connection(srv):
    with connect(srv.url, max_size=None) as ws:
        ws.recv()  # metadata
        ws.send(b"\x00" * (2 << 20))
        with pytest.raises(Exception):
            ws.recv(timeout=5)
        assert ws.close_code == 1009  # message too big
    with connect(srv.url) as ws:  # the server goes on
        ws.recv()
        ws.send(P.packb({"prompt": "ok", "observation/state": np.zeros(8)}))
        assert P.unpackb(ws.recv(timeout=5))["actions"].shape == (1, 7)


def test_a_bad_action_spec_gets_one_line_without_server_paths(srv):
    with connect(srv.url) as ws:
        ws.recv()
        ws.send(P.packb({P.CTRL: "episode_start", "action_spec": [1, 2, 3]}))
        msg = ws.recv(timeout=5)
        assert isinstance(msg, str) and "action_spec must be a map" in msg
        assert "\n" not in msg and "Traceback" not in msg and "/" not in msg.split("map")[0]


def test_healthz_reports_a_hung_policy(srv):
    def call():
        with connect(srv.url) as ws:
            ws.recv()
            ws.send(P.packb({"prompt": "hang", "observation/state": np.zeros(8)}))
            ws.recv(timeout=10)

    t = threading.Thread(target=call)
    t.start()
    seen = []
    while t.is_alive() and not (seen and seen[-1][0] == 503):  # poll: a loaded machine starts the call late
        time.sleep(0.2)
        h = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
        h.request("GET", "/healthz")
        r = h.getresponse()
        seen.append((r.status, r.read()))
    assert seen and seen[-1][0] == 503 and b"HUNG" in seen[-1][1]
    t.join()
    h = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
    h.request("GET", "/healthz")
    r = h.getresponse()
    assert r.status == 200 and b"last successful call" in r.read()
