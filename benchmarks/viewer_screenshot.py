"""What a new user's browser shows when it first opens `ns-viewer` on a run: one headless-Chromium screenshot.

    python benchmarks/viewer_screenshot.py --load-config outputs/sample/dualdiff3d/demo/config.yml \
        --out docs/images/viewer-first-view.png

Starts `ns-viewer --load-config ...` on a free port, waits until it serves, lets headless Chromium (software WebGL)
open the page for --wait-s seconds of virtual time, saves its screenshot and stops the viewer. Needs a `chromium`
(Debian: `apt-get install chromium`) or `--browser PATH`. The picture is checked by eye: the scene (not an empty
dark view) from the first training camera, with the training frustums and the pool's orange pseudo-view frustums.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_served(url: str, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"ns-viewer exited with {proc.returncode} before serving {url}")
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(1)
    raise SystemExit(f"ns-viewer did not serve {url} within {timeout_s:.0f} s")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--load-config", type=Path, required=True, help="a run's config.yml")
    parser.add_argument("--out", type=Path, required=True, help="screenshot PNG")
    parser.add_argument("--browser", default=shutil.which("chromium") or shutil.which("chromium-browser"))
    parser.add_argument("--size", default="1280,800", help="browser window WIDTH,HEIGHT")
    parser.add_argument("--wait-s", type=float, default=40.0, help="virtual time the page runs before the shot")
    args = parser.parse_args(argv)
    if not args.browser:
        raise SystemExit("no chromium found: install it (apt-get install chromium) or pass --browser")
    if not args.load_config.is_file():
        raise SystemExit(f"{args.load_config}: no such config.yml")
    port = free_port()
    viewer = subprocess.Popen([str(Path(sys.executable).parent / "ns-viewer"), "--load-config", str(args.load_config),
                               "--viewer.websocket-port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        url = f"http://127.0.0.1:{port}"
        wait_until_served(url, viewer, timeout_s=300)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        shot = subprocess.run([args.browser, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                               "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", f"--window-size={args.size}",
                               f"--virtual-time-budget={int(args.wait_s * 1000)}", f"--screenshot={args.out.resolve()}",
                               url], capture_output=True, text=True, timeout=600)
        if shot.returncode != 0 or not args.out.is_file():
            raise SystemExit(f"chromium failed ({shot.returncode}):\n{shot.stderr[-2000:]}")
        print(f"[viewer-screenshot] {args.out} ({url}, {args.load_config})")
        return 0
    finally:
        viewer.terminate()
        try:
            viewer.wait(timeout=30)
        except subprocess.TimeoutExpired:
            viewer.kill()


if __name__ == "__main__":
    raise SystemExit(main())
