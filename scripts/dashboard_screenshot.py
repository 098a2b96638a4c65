"""The README's dashboard picture: a bus run of 4 agents with `--dashboard`, a1 killed after a while, the page
screenshotted by headless chromium (Debian's chromium and chromium-driver, as tests/test_dashboard.py).

    python scripts/dashboard_screenshot.py --out docs/figures/dashboard.png
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from qrts_swarm.bus.session import free_port


def qrts(*args: str) -> list[str]:
    return [sys.executable, "-m", "qrts_swarm", *args]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="the PNG to write")
    parser.add_argument("--seconds", type=float, default=40.0, help="how long the run learns before the picture")
    args = parser.parse_args()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    work = Path(tempfile.mkdtemp(prefix="qrts-dashboard-"))
    listen = f"127.0.0.1:{free_port()}"
    run = subprocess.Popen(qrts("run", "--out", str(work / "run"), "--agents", "4", "--episodes", "1", "--iterations",
                                "200000", "--quiet", "--dashboard", listen), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    options = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,1060"):
        options.add_argument(arg)
    options.binary_location = shutil.which("chromium")
    driver = webdriver.Chrome(options=options, service=Service(shutil.which("chromedriver")))
    try:
        url = f"http://{listen}/"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the page serves from the run's first tick
            try:
                with urllib.request.urlopen(url + "api/frame", timeout=5) as response:
                    if json.loads(response.read()).get("tick"):
                        break
            except OSError:
                time.sleep(0.5)
        time.sleep(args.seconds / 2)
        subprocess.run(qrts("ctl", "--run", str(work / "run"), "kill", "a1"), check=True, capture_output=True)
        time.sleep(args.seconds / 2)
        driver.get(url)
        time.sleep(4)  # the page fetches /api/run, then draws the stream's frames
        args.out.parent.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(args.out))
        print(f"wrote {args.out}")
    finally:
        driver.quit()
        run.send_signal(signal.SIGINT)  # the launcher stops its nodes and the dashboard
        run.wait(timeout=120)
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
