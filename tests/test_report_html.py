"""The HTML report: one self-contained file (tables, plots, gallery), its size budget, `report --format html`,
the report.html `eval` leaves behind, and the page as a real browser (headless Chromium) shows it.

The browser test drives Debian's Chromium over the DevTools protocol (``websockets``): it loads the file
from disk, collects every console error, uncaught exception and failed load, checks the tables, plots and
video elements in the DOM, loads one video to check it decodes, clicks the gallery filter, and saves a
full-page screenshot (``report.png`` in the test's tmp dir). Chromium comes from ``tests/setup_chromium.sh``
(`make test` runs it through `make system`); without it the test is skipped and says so.
"""
import base64
import json
import re
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

from fake_runs import calvin_run, libero_runs, simpler_run
from vla_bench.cli import main
from vla_bench.html_report import HtmlOptions, write_html
from vla_bench.report import load_runs

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-extensions", "--mute-audio", "--hide-scrollbars"]


@pytest.fixture(scope="module")
def calvin(tmp_path_factory):
    return calvin_run(tmp_path_factory.mktemp("calvin") / "calvin-ABC_D-expert", n=40, error_every=13,
                      deviations=("TinyRenderer images instead of EGL",))


def external_refs(doc: str) -> list[str]:
    """src/href values that would need a server or the network (anything but data:, #anchors, relative)."""
    refs = re.findall(r'(?:src|href|poster)="([^"]*)"', doc)
    return [r for r in refs if re.match(r"^[a-z]+:", r) and not r.startswith("data:")]


def test_calvin_page_is_self_contained_with_tables_plots_and_gallery(tmp_path, calvin):
    path, stats = write_html(load_runs([calvin]), tmp_path / "report.html")
    doc = path.read_text()
    assert not external_refs(doc) and "<link rel=\"stylesheet\"" not in doc and "<script src" not in doc
    assert 'id="table-calvin"' in doc and 'id="table-calvin_per_subtask"' in doc
    assert "UD-VLA (paper)" in doc and 'class="published"' in doc and '<span class="ci">' in doc
    assert stats.plots == 3 and doc.count('src="data:image/svg+xml;base64,') == 3  # rates, chain length, subtasks
    assert "TinyRenderer images instead of EGL" in doc and "Errored episodes (3" in doc
    # gallery: first 12 failures then 6 successes, failures first; the rest counted, posters are small JPEGs
    cards = re.findall(r'<div class="card (\w+)" data-episode="(seq\d+)"', doc)
    assert len(cards) == 18 and [o for o, _ in cards[:12]] != ["success"] * 12
    assert all(o != "success" for o, _ in cards[:12]) and all(o == "success" for o, _ in cards[12:])
    assert stats.left_out == 40 - 18 and f"{40 - 18} more are in" in doc
    assert doc.count('preload="none"') == 18 and doc.count('poster="data:image/jpeg;base64,') == 18
    assert stats.videos_embedded == 18 and doc.count('src="data:video/mp4;base64,') == 18
    assert "failed at subtask" in doc and "&#10007;" in doc
    data = json.loads(re.search(r'<script type="application/json" id="report-data">(.*?)</script>', doc,
                                re.S).group(1).replace("<\\/", "</"))
    assert data["schema_version"] == 2 and data["runs"][0]["errors"] == 3


def test_budget_links_videos_by_relative_path(tmp_path, calvin):
    out = tmp_path / "elsewhere" / "report.html"
    budget = 0.2  # MB: room for the page and posters, not for the videos
    path, stats = write_html(load_runs([calvin]), out, HtmlOptions(budget_mb=budget))
    doc = path.read_text()
    assert stats.videos_linked + stats.videos_embedded == 18 and stats.videos_linked > 0
    assert stats.bytes <= budget * 1e6 and len(doc.encode()) == stats.bytes
    links = re.findall(r'<source src="([^"]+\.mp4)"', doc)
    assert len(links) == stats.videos_linked
    assert all((out.parent / link).is_file() for link in links), links[:3]
    _, cheap = write_html(load_runs([calvin]), tmp_path / "cheap.html", HtmlOptions(embed_videos=False))
    assert cheap.videos_embedded == 0 and cheap.videos_linked == 18


def test_gallery_cap_and_large_run_stay_small(tmp_path):
    run = calvin_run(tmp_path / "big", n=300, seed=3)
    path, stats = write_html(load_runs([run]), tmp_path / "r.html", HtmlOptions(failures=5, successes=2))
    assert stats.left_out == 300 - 7 and path.read_text().count('class="card ') == 7
    assert stats.bytes < 2e6


def test_libero_and_simpler_plots_come_from_their_layouts(tmp_path):
    runs = load_runs(libero_runs(tmp_path) + [simpler_run(tmp_path / "s")])
    path, stats = write_html(runs, tmp_path / "report.html")
    doc = path.read_text()
    # LIBERO: per-suite bars + per-task bars; SimplerEnv: success and grasp rates; no chain plot, no gallery
    assert stats.plots == 4 and "Chain length" not in doc and 'class="card' not in doc
    for title in ("LIBERO: success rate per suite", "LIBERO: success per task", "SimplerEnv-WidowX: success rate",
                  "SimplerEnv-WidowX: grasp rate"):
        assert f'alt="{title}' in doc, title
    assert 'href="#suite-libero"' in doc and 'href="#suite-simpler"' in doc and "stand-in asset files" in doc


def test_report_cli_writes_html(tmp_path, calvin, capsys):
    out = tmp_path / "report"
    assert main(["report", str(calvin), "--reference", "--format", "html", "--out", str(out), "--gallery", "4"]) == 0
    printed = capsys.readouterr().out
    assert "report.html" in printed and "embedded" in printed
    doc = (out / "report.html").read_text()
    assert doc.count('class="card ') == 6 and (out / "report.json").exists() and (out / "report.md").exists()


def test_eval_leaves_report_html_behind(tmp_path, capsys):
    rc = main(["eval", "--suite", "vla_bench.testing:ToySuite", "--policy", "vla_bench.testing:ToyExpert",
               "--suite-arg", "num_episodes=3", "--workers", "0", "--results-dir", str(tmp_path), "--video",
               "--no-progress", "--run-name", "toy"])
    assert rc == 0
    doc = (tmp_path / "toy" / "report.html").read_text()
    assert 'id="table-toy"' in doc and doc.count("<video") == 3
    capsys.readouterr()


# ------------------------------------------------------------------------------------------ the browser

def chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


class Browser:
    """Headless Chromium on a DevTools websocket: send commands, keep every event."""

    def __init__(self, binary: str, width: int = 1280, height: int = 900):
        self.profile = tempfile.mkdtemp(prefix="vla-bench-chromium-")
        self.log = open(Path(self.profile) / "stderr.log", "wb")
        self.proc = subprocess.Popen([binary, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}",
                                      "--remote-debugging-port=0", f"--window-size={width},{height}", "about:blank"],
                                     stdout=subprocess.DEVNULL, stderr=self.log)
        port_file = Path(self.profile) / "DevToolsActivePort"
        deadline = time.time() + 60
        while not (port_file.exists() and port_file.read_text().count("\n") >= 1):
            if self.proc.poll() is not None or time.time() > deadline:
                self.close()
                raise RuntimeError("chromium did not start: " + (Path(self.profile) / "stderr.log").read_text()[-2000:])
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        page = next(t for t in targets if t["type"] == "page")
        from websockets.sync.client import connect

        self.ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=20).__enter__()
        self.next_id, self.events = 0, []

    def send(self, method: str, timeout: float = 60, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        deadline = time.time() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.time())))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def wait_for(self, event: str, timeout: float = 60) -> dict:
        for e in self.events:
            if e.get("method") == event:
                return e
        deadline = time.time() + timeout
        while time.time() < deadline:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.time())))
            self.events.append(msg)
            if msg.get("method") == event:
                return msg
        raise TimeoutError(event)

    def js(self, expression: str, timeout: float = 60):
        res = self.send("Runtime.evaluate", timeout=timeout, expression=expression, returnByValue=True,
                        awaitPromise=True)
        if "exceptionDetails" in res:
            raise RuntimeError(f"page script failed: {res['exceptionDetails']}")
        return res["result"].get("value")

    def errors(self) -> list[str]:
        out = []
        for e in self.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.exceptionThrown":
                out.append("exception: " + json.dumps(p.get("exceptionDetails", {}))[:500])
            elif m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append("console." + p["type"] + ": " + json.dumps(p.get("args"))[:500])
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append("log: " + p["entry"].get("text", "")[:500])
        return out

    def close(self):
        try:
            if getattr(self, "ws", None):
                self.ws.close()
        finally:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(10)
            self.log.close()
            shutil.rmtree(self.profile, ignore_errors=True)


PAGE_FACTS = """(() => {
  const imgs = [...document.querySelectorAll('figure.plot img')];
  const vids = [...document.querySelectorAll('.gallery video')];
  return {
    title: document.title,
    tables: [...document.querySelectorAll('table.report')].map(t => t.id),
    rows: document.querySelectorAll('table.report tbody tr').length,
    published: document.querySelectorAll('tr.published').length,
    plots: imgs.length,
    plotsDrawn: imgs.filter(i => i.complete && i.naturalWidth > 100 && i.naturalHeight > 100).length,
    videos: vids.length,
    preloadNone: vids.filter(v => v.getAttribute('preload') === 'none').length,
    posters: vids.filter(v => (v.getAttribute('poster') || '').startsWith('data:image/jpeg')).length,
    cards: document.querySelectorAll('.card').length,
    canPlayH264: document.createElement('video').canPlayType('video/mp4; codecs="avc1.42E01E"'),
    reportData: JSON.parse(document.getElementById('report-data').textContent).schema_version,
  };
})()"""

LOAD_VIDEO = """(which) => new Promise(resolve => {
  const vids = [...document.querySelectorAll('.gallery video')];
  const v = which === 'first' ? vids[0] : vids[vids.length - 1];
  const done = (ok, why) => resolve({ok, why, w: v.videoWidth, h: v.videoHeight, duration: v.duration,
                                      state: v.readyState, src: v.currentSrc.slice(0, 40)});
  v.addEventListener('loadeddata', () => done(true, 'loadeddata'), {once: true});
  v.querySelector('source').addEventListener('error', () => done(false, 'source error'), {once: true});
  setTimeout(() => done(false, 'timeout'), 15000);
  v.scrollIntoView();  // loading="lazy": Chromium loads a video only near the viewport
  v.preload = 'auto'; v.load();
})"""

FILTER = """(() => {
  document.querySelector('.filters button[data-show="failure"]').click();
  const shown = [...document.querySelectorAll('.card')].filter(c => getComputedStyle(c).display !== 'none');
  const onlyFailures = shown.every(c => !c.classList.contains('success'));
  document.querySelector('.filters button[data-show="all"]').click();
  return {shown: shown.length, onlyFailures};
})()"""


@pytest.mark.slow
def test_the_report_in_headless_chromium(tmp_path, calvin):
    binary = chromium()
    if binary is None:
        pytest.skip("chromium is not installed (bash tests/setup_chromium.sh installs Debian's package; "
                    "`make test` runs it): the HTML report was not checked in a browser")
    runs = load_runs([calvin])
    _, linked = write_html(runs, tmp_path / "linked.html", HtmlOptions(embed_videos=False))
    _, embedded = write_html(runs, tmp_path / "embedded.html")
    half = (linked.bytes + embedded.bytes) / 2 / 1e6  # a budget that embeds some videos and links the others
    path, stats = write_html(runs, tmp_path / "report.html", HtmlOptions(budget_mb=half))
    assert stats.videos_embedded >= 1 and stats.videos_linked >= 1  # both kinds of video source on the page
    browser = Browser(binary)
    try:
        for domain in ("Page", "Runtime", "Log"):
            browser.send(f"{domain}.enable")
        browser.send("Page.navigate", url=path.resolve().as_uri())
        browser.wait_for("Page.loadEventFired")
        facts = browser.js(PAGE_FACTS)
        assert facts["tables"] == ["table-calvin", "table-calvin_per_subtask", "table-calvin_outcomes"], facts
        bars = browser.js("""(() => [...document.querySelectorAll('.outcomes .obar')].map(b =>
            [b.getBoundingClientRect().width, [...b.children].reduce((w, s) => w + s.getBoundingClientRect().width, 0)]))()""")
        assert bars and all(full > 100 and abs(full - 2 - filled) < 3 for full, filled in bars), bars  # stacked to 100%
        assert browser.js("document.querySelectorAll('.outcomes a.outcome-link').length") >= 1
        assert facts["rows"] > 10 and facts["published"] >= 10
        assert facts["plots"] == 3 and facts["plotsDrawn"] == 3, facts
        assert facts["videos"] == 18 and facts["preloadNone"] == 18 and facts["posters"] == 18
        assert facts["reportData"] == 2
        filt = browser.js(FILTER)
        assert filt["onlyFailures"] and filt["shown"] == 12
        if facts["canPlayH264"]:  # one embedded (base64) and one linked (relative path) video decode
            for which, kind in (("first", "data:video/mp4"), ("last", "file:")):
                video = browser.js(f"({LOAD_VIDEO})('{which}')", timeout=30)
                assert video["ok"] and video["w"] == 64 and video["h"] == 48, video
                assert video["src"].startswith(kind), video
            browser.js("window.scrollTo(0, 0)")
        metrics = browser.send("Page.getLayoutMetrics")
        height = int(min(metrics["cssContentSize"]["height"], 12000))
        browser.send("Emulation.setDeviceMetricsOverride", width=1280, height=height, deviceScaleFactor=1,
                     mobile=False)
        shot = browser.send("Page.captureScreenshot", format="png", captureBeyondViewport=True)
        png = tmp_path / "report.png"
        png.write_bytes(base64.b64decode(shot["data"]))
        assert png.stat().st_size > 20_000
        time.sleep(0.3)
        browser.send("Runtime.evaluate", expression="1")  # drain events that arrived meanwhile
        errors = browser.errors()
        assert not errors, errors
        print(f"screenshot: {png}")
    finally:
        browser.close()
