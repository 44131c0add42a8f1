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


# ------------------------------------------------------------------ issue #29: exhaustion, keys, exposure

from websockets.exceptions import InvalidStatus  # noqa: E402

from vla_bench.adapters.remote import server as S  # noqa: E402
from vla_bench.cli import main as cli_main  # noqa: E402


def _status(url, key=None):
    headers = {"Authorization": f"Api-Key {key}"} if key else None
    try:
        with connect(url, additional_headers=headers, open_timeout=10) as ws:
            ws.recv(timeout=5)
            return 101
    except InvalidStatus as exc:
        return exc.response.status_code


def test_connections_beyond_the_cap_get_503_until_one_closes():
    s = PolicyServer(Slow(), port=0, max_connections=2).start()
    try:
        with connect(s.url) as b:
            b.recv(timeout=5)
            with connect(s.url) as a:
                a.recv(timeout=5)
                assert _status(s.url) == 503
                with pytest.raises(InvalidStatus) as info:
                    with connect(s.url, open_timeout=10):
                        pass
                assert b"--max-connections 2" in info.value.response.body
            deadline = time.monotonic() + 5
            while s._open > 1 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert _status(s.url) == 101
    finally:
        s.stop()


def test_pipelining_clients_stay_within_the_documented_memory_bound():
    """README: RSS <= idle + max_connections x (max_queue + 3) x max_frame_mb (bounded loop, 127.0.0.1 only)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_serve_memory.py"
    spec = importlib.util.spec_from_file_location("bench_serve_memory", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    r = bench.measure(connections=12, frame_mb=4.0, frames=6,
                      server_args=("--max-connections", "8", "--max-frame-mb", "4.5"))
    assert r["failed_connections"] == 4 and r["answered"] == 8 * 6  # the cap held: 4 refused
    assert r["peak_rss_mb"] - r["base_rss_mb"] <= 8 * (1 + 3) * 4.5 * 1.048576, r  # MiB of RSS vs MB limit


def test_wrong_keys_back_off_then_lock_the_address_out_with_few_log_lines(caplog):
    s = PolicyServer(Slow(), port=0, api_key="right", max_key_failures=3, lockout_s=1.5).start()
    try:
        caplog.set_level("WARNING", logger="vla_bench.remote.server")
        t0 = time.monotonic()
        codes = [_status(s.url, "wrong") for _ in range(3)]
        assert codes == [401, 401, 401] and time.monotonic() - t0 >= 0.05 + 0.1 + 0.2  # growing delay
        codes = [_status(s.url, f"guess{i}") for i in range(200)]
        assert set(codes) == {429}
        assert _status(s.url, "right") == 429  # locked out: the key is not even compared
        refusals = [r for r in caplog.records if "refused" in r.getMessage()]
        assert 2 <= len(refusals) <= 4, [r.getMessage() for r in refusals]
        assert any("locked out for 2 s" in r.getMessage() for r in refusals)
        time.sleep(1.6)
        assert _status(s.url, "right") == 101
    finally:
        s.stop()


def test_api_key_from_a_file_and_a_warning_for_the_command_line(tmp_path, caplog, monkeypatch):
    import argparse

    parser = S.add_serve_arguments(argparse.ArgumentParser())
    monkeypatch.delenv("VLA_BENCH_API_KEY", raising=False)
    f = tmp_path / "key"
    f.write_text("s3cret\n")
    caplog.set_level("WARNING", logger="vla_bench.remote.server")
    assert S.api_key_from(parser.parse_args(["--policy", "zero", "--api-key-file", str(f)])) == "s3cret"
    assert not caplog.records
    monkeypatch.setenv("VLA_BENCH_API_KEY", "fromenv")
    assert S.api_key_from(parser.parse_args(["--policy", "zero"])) == "fromenv" and not caplog.records
    assert S.api_key_from(parser.parse_args(["--policy", "zero", "--api-key", "visible"])) == "visible"
    assert "visible to every user" in caplog.records[-1].getMessage()
    f.write_text("\n")
    with pytest.raises(S.VlaBenchError, match="is empty"):
        S.api_key_from(parser.parse_args(["--policy", "zero", "--api-key-file", str(f)]))
    with pytest.raises(S.VlaBenchError, match="cannot read --api-key-file"):
        S.api_key_from(parser.parse_args(["--policy", "zero", "--api-key-file", str(tmp_path / "none")]))


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.7", "gpu-box"])
def test_serving_beyond_loopback_without_a_key_is_refused(host, capsys, monkeypatch):
    monkeypatch.delenv("VLA_BENCH_API_KEY", raising=False)
    assert cli_main(["serve", "--policy", "zero", "--host", host, "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert f"refusing to serve on {host} without an API key" in err and "--allow-no-key" in err
    assert "Traceback" not in err and err.count("\n") == 1
    S.check_exposure(host, None, allow_no_key=True)  # said explicitly: allowed (with a warning)
    S.check_exposure(host, "k")
    S.check_exposure("127.0.0.1", None)
    S.check_exposure("::1", None)


def test_ipv6_addresses_are_printed_in_brackets():
    assert S._host_in_url("::") == "[::]" and S._host_in_url("::1") == "[::1]"
    assert S._host_in_url("127.0.0.1") == "127.0.0.1" and S._host_in_url("[::1]") == "[::1]"
    try:
        s = PolicyServer(Slow(), host="::1", port=0).start()
    except Exception as exc:  # no IPv6 loopback here
        pytest.skip(f"no IPv6 loopback: {exc}")
    try:
        assert s.url == f"ws://[::1]:{s.port}" and _status(s.url) == 101
    finally:
        s.stop()
