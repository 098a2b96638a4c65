"""`qrts-swarm dashboard` in a real browser (Debian's headless chromium through chromium-driver) against a live
bus run: the robots drawn are the members `monitor` lists, a kill shows within 2 s and a spawn appears, the
curves grow; control needs the printed token. .ci/run installs the browser; elsewhere the tests skip without it."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
import urllib.error
import urllib.request

import pytest

from qrts_swarm.bus.session import free_port
from test_distributed import LiveRun, cli  # tests/test_distributed.py

pytestmark = pytest.mark.timeout(180)
CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
ROBOTS_JS = "return [...document.querySelectorAll('#robots li')].map(e => [e.dataset.id, e.dataset.state])"


@pytest.fixture(scope="module")
def browser():
    if not (CHROMIUM and DRIVER):
        if os.environ.get("CI"):
            pytest.fail("CI: chromium and chromium-driver are missing (.ci/run installs them with apt-get)")
        pytest.skip("no chromium / chromedriver (apt-get install chromium chromium-driver)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,1000"):
        options.add_argument(arg)
    options.binary_location = CHROMIUM
    driver = webdriver.Chrome(options=options, service=Service(DRIVER))
    yield driver
    driver.quit()


def until(check, timeout: float, every: float = 0.1):
    """`check()`'s first truthy value within `timeout` s, else None."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(every)
    return None


def start_dashboard(out, *extra: str) -> tuple[subprocess.Popen, str]:
    port = free_port()
    proc = subprocess.Popen(cli("dashboard", "--run", str(out), "--listen", f"127.0.0.1:{port}", *extra),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    for line in proc.stdout:  # "dashboard of run R: URL", once it listens (log lines may come before)
        seen.append(line)
        if match := re.search(r"dashboard of run \S+: (http://\S+)", line):
            return proc, match.group(1)
    raise AssertionError(f"the dashboard exited ({proc.wait()}): {''.join(seen)[-2000:]}")


def post(url: str, body: dict, token: str | None = None) -> tuple[int, dict]:
    headers = {"Content-Type": "application/json", **({"Authorization": f"Bearer {token}"} if token else {})}
    request = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read())


def test_the_page_follows_a_live_run_through_a_kill_and_a_spawn(tmp_path, browser):
    out = tmp_path / "run"
    live = LiveRun(out, "--agents", "3", "--episodes", "1", "--iterations", "40000")
    board = None
    try:
        live.connect()
        live.wait_tick(30)
        board, url = start_dashboard(out, "--allow-control")
        browser.get(url)
        robots = lambda: dict(browser.execute_script(ROBOTS_JS))
        assert until(lambda: len(robots()) == 3, 30), browser.page_source[-2000:]

        listed = json.loads(subprocess.run(cli("monitor", "--run", str(out), "--json", "--once"), check=True,
                                           capture_output=True, text=True, timeout=60).stdout)
        alive = {m["id"] for m in listed["members"] if m["role"] == "agent" and m["alive"]}
        drawn = robots()
        assert {r for r, state in drawn.items() if state != "gone"} == alive == {"a0", "a1", "a2"}
        members = browser.execute_script("return [...document.querySelectorAll('#members tbody tr')]"
                                         ".map(r => r.dataset.id)")
        assert set(members) >= {"a0", "a1", "a2", "world", "coordinator"}

        points = int(browser.find_element("id", "curve-srp").get_attribute("data-points"))
        subprocess.run(cli("ctl", "--run", str(out), "kill", "a1"), check=True, capture_output=True, timeout=30)
        killed_at = time.monotonic()
        assert until(lambda: robots().get("a1") == "gone", 10)
        assert time.monotonic() - killed_at <= 2.0  # the page shows a kill within 2 s
        subprocess.run(cli("ctl", "--run", str(out), "spawn", "--id", "a3"), check=True, capture_output=True, timeout=30)
        assert until(lambda: robots().get("a3") in ("learning", "avoiding", "holding"), 20), robots()
        grown = until(lambda: int(browser.find_element("id", "curve-srp").get_attribute("data-points")) >= points + 3, 20)
        assert grown, "the curves did not grow"
        assert int(browser.find_element("id", "curve-mcr").get_attribute("data-points")) > 0

        token = url.split("token=")[1]
        api = url.split("?")[0] + "api/control"
        assert post(api, {"op": "heal"})[0] == 403  # no token
        assert post(api, {"op": "heal"}, token="wrong")[0] == 403
        assert post(api, {"op": "explode"}, token=token)[0] == 400
        status, answer = post(api, {"op": "heal"}, token=token)
        assert status == 200 and answer["ok"], answer
        assert live.proc.poll() is None  # nothing the page was sent stopped the run
    finally:
        if board is not None:
            board.terminate()
            board.wait(timeout=10)
        live.close()


def test_a_run_on_two_sites_is_drawn_as_two_arenas_each_with_its_robots(tmp_path, browser):
    out = tmp_path / "run"
    live = LiveRun(out, "--agents", "4", "--sites", "2", "--episodes", "1", "--iterations", "40000")
    board = None
    try:
        live.connect()
        board, url = start_dashboard(out)
        browser.get(url)
        robots = lambda: dict(browser.execute_script(ROBOTS_JS))  # noqa: E731
        assert until(lambda: set(robots()) == {"a0", "a1", "a2", "a3"}, 60), browser.page_source[-2000:]
        assert browser.find_element("id", "arena").get_attribute("data-sites") == "2"
        with urllib.request.urlopen(url + "api/frame", timeout=30) as response:
            frame = json.loads(response.read())
        assert {r["id"]: r["site"] for r in frame["robots"]} == {"a0": 0, "a1": 1, "a2": 0, "a3": 1}
        assert [s["site"] for s in frame["sites"]] == [0, 1]
        members = browser.execute_script("return [...document.querySelectorAll('#members tbody tr')].map(r => r.dataset.id)")
        assert {"world-0", "world-1"} <= set(members)
        assert not [e for e in browser.get_log("browser") if e["source"] == "javascript"]  # no script error on the page
    finally:
        if board is not None:
            board.terminate()
            board.wait(timeout=10)
        live.close()


def test_without_allow_control_the_page_has_no_control(tmp_path):
    out = tmp_path / "run"
    live = LiveRun(out, "--agents", "2", "--episodes", "1", "--iterations", "20000")
    board = None
    try:
        live.connect()
        live.wait_tick(10)
        board, url = start_dashboard(out)
        assert "token" not in url and url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url + "api/run", timeout=30) as response:
            run = json.loads(response.read())
        assert run["control"] is False and run["run_id"] == live.run_id and len(run["track"]["outer"]) > 10
        assert post(url + "api/control", {"op": "kill", "id": "a0"})[0] == 404
        with urllib.request.urlopen(url, timeout=30) as response:  # the page itself: the package's, nothing fetched
            page = response.read().decode()
        assert "dashboard.js" in page and "http" not in page.replace("http-equiv", "")
        rebound = urllib.request.Request(url + "api/frame", headers={"Host": "attacker.example"})
        with pytest.raises(urllib.error.HTTPError) as refused:  # DNS rebinding: a foreign Host is refused
            urllib.request.urlopen(rebound, timeout=30)
        assert refused.value.code == 400
        with urllib.request.urlopen(url + "api/stream", timeout=30) as stream:  # Server-Sent Events of JSON frames
            assert stream.headers["content-type"].startswith("text/event-stream")
            frames = []
            for raw in stream:
                line = raw.decode().strip()
                if line.startswith("data: "):
                    frames.append(json.loads(line[6:]))
                if len(frames) == 3:
                    break
        ticks = [f["tick"] for f in frames if f.get("tick") is not None]
        assert len(ticks) >= 2 and ticks[-1] > ticks[0]
        assert {"robots", "members", "curves", "faults", "partition", "srp", "mcr"} <= set(frames[-1])
    finally:
        if board is not None:
            board.terminate()
            board.wait(timeout=10)
        live.close()


def test_run_with_dashboard_serves_the_page_for_the_run_and_stops_it_after(tmp_path):
    out, listen = tmp_path / "run", f"127.0.0.1:{free_port()}"
    run = subprocess.Popen(cli("run", "--out", str(out), "--agents", "2", "--episodes", "1", "--iterations", "3000",
                               "--quiet", "--dashboard", listen), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    def served():
        try:
            with urllib.request.urlopen(f"http://{listen}/api/frame", timeout=2) as response:
                return json.loads(response.read()).get("tick")
        except OSError:
            return None
    tick = until(served, 60, every=0.3)
    output, _ = run.communicate(timeout=120)
    assert run.returncode == 0, output[-2000:]
    assert tick is not None, output[-2000:]
    assert f"dashboard: http://{listen}/" in output
    assert served() is None  # gone with the run
    assert "dashboard of run" in (out / "logs" / "dashboard.log").read_text()
