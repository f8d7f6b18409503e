"""A screenshot of a run's MCAP file in Foxglove Studio, taken in headless Chromium.

A developer tool for the docs (``docs/guides/looking-at-a-run.md``); the test suite does not run it.
Foxglove's app is not on the package registries this project reaches, but the last open-source
Foxglove Studio (1.48.0, MPL-2.0) is on npm as ``@foxglove/studio-base``, whose package ships the
app's prebuilt browser bundle (``assets/``, 36 MB packed, 181 MB unpacked). The first run fetches it
with ``npm pack`` (with React 17, which the bundle expects from the page) into a cache folder
outside the repository; nothing is built. Then the script:

1. serves ``scripts/foxglove/`` (a page that mounts the app, and the layout ``layout.json``), the
   bundle and the MCAP file on 127.0.0.1, with HTTP range requests, which Foxglove's remote-file
   source needs;
2. opens ``index.html?ds=remote-file&ds.url=...&layoutId=bevsplit&time=...`` in headless Chromium
   (Debian's package; WebGL on SwiftShader), the URL parameters Foxglove's web app takes: the file,
   the layout, and the time to seek to (by default the middle ``/telemetry`` message);
3. waits for the file to load, closes the left sidebar, writes the screenshot and prints the
   app's "Problems" list (the channels it could not read).

Usage::

    PYTHONPATH=$PWD python scripts/foxglove_screenshot.py runs/demo/run.mcap \\
        --out docs/images/foxglove-studio.png
"""

from __future__ import annotations

import argparse
import functools
import http.server
import os
import re
import shutil
import subprocess
import tarfile
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

from mcap.reader import make_reader

from tests.headless_chromium import Chromium

PAGE = Path(__file__).resolve().parent / "foxglove"
STUDIO = "@foxglove/studio-base@1.48.0"
REACT = ("react@17.0.2", "react-dom@17.0.2")
DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "bevsplit"


def fetch_bundle(cache: Path) -> Path:
    """The app's bundle and React in ``cache/foxglove-studio-1.48.0`` (``npm pack`` once)."""
    site = cache / "foxglove-studio-1.48.0"
    if (site / "studio" / "index.js").is_file() and (site / "vendor").is_dir():
        return site
    npm = shutil.which("npm")
    if npm is None:
        raise SystemExit("foxglove_screenshot: needs npm (Node.js) to fetch the bundle")
    with tempfile.TemporaryDirectory(dir=cache if cache.exists() else None) as tmp:
        subprocess.run([npm, "pack", "--silent", STUDIO, *REACT, "--pack-destination", tmp],
                       check=True, stdout=subprocess.DEVNULL)  # fmt: skip
        staging = Path(tmp) / "site"
        (staging / "vendor").mkdir(parents=True)
        for tgz in Path(tmp).glob("*.tgz"):
            with tarfile.open(tgz) as tar:
                for m in tar.getmembers():
                    if tgz.name.startswith("foxglove-studio-base") and m.name.startswith(
                        "package/assets/"
                    ):
                        m.name = "studio/" + m.name.removeprefix("package/assets/")
                        tar.extract(m, staging, filter="data")
                    elif re.fullmatch(r"package/umd/react(-dom)?\.production\.min\.js", m.name):
                        m.name = "vendor/" + Path(m.name).name
                        tar.extract(m, staging, filter="data")
        site.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(site, ignore_errors=True)
        staging.rename(site)
    return site


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Static files with single byte ranges (``Range: bytes=a-b``), and the MCAP at /run.mcap."""

    mcap: Path

    def log_message(self, *args) -> None:  # quiet
        pass

    def translate_path(self, path: str) -> str:
        if path.split("?")[0] == "/run.mcap":
            return str(self.mcap)
        return super().translate_path(path)

    def end_headers(self) -> None:
        self.send_header("Accept-Ranges", "bytes")
        super().end_headers()

    def send_head(self):
        path = Path(self.translate_path(self.path))
        m = re.fullmatch(r"bytes=(\d+)-(\d*)", self.headers.get("Range", ""))
        if m is None or not path.is_file():
            self._left = None
            return super().send_head()
        size = path.stat().st_size
        start, end = int(m[1]), min(int(m[2]) if m[2] else size - 1, size - 1)
        f = path.open("rb")
        f.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        self._left = end - start + 1
        return f

    def copyfile(self, source, outputfile) -> None:
        if self._left is None:
            super().copyfile(source, outputfile)
        else:
            outputfile.write(source.read(self._left))


def serve(site: Path, mcap: Path) -> http.server.ThreadingHTTPServer:
    """``site`` with the page's files over it, on an ephemeral 127.0.0.1 port, in a thread."""
    for name in ("index.html", "boot.js", "layout.json"):
        shutil.copyfile(PAGE / name, site / name)
    handler = type("Handler", (_Handler,), {"mcap": mcap.resolve()})
    server = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(handler, directory=str(site))
    )
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def middle_telemetry_time(mcap: Path) -> int:
    """The log time (ns) of the middle ``/telemetry`` message: a frame in the run's middle."""
    with mcap.open("rb") as f:
        times = [m.log_time for _s, _c, m in make_reader(f).iter_messages(topics=["/telemetry"])]
    if not times:
        raise SystemExit(f"foxglove_screenshot: {mcap} has no /telemetry message")
    return times[len(times) // 2]


def rfc3339(ns: int) -> str:
    stamp = datetime.fromtimestamp(ns // 1_000_000_000, UTC).strftime("%Y-%m-%dT%H:%M:%S")
    return f"{stamp}.{ns % 1_000_000_000:09d}Z"


def _evaluate(browser: Chromium, js: str):
    reply = browser.call("Runtime.evaluate", {"expression": js, "returnByValue": True})
    return reply.get("result", {}).get("value")


# the left sidebar's data-source button, pressed to close it; the "Problems" tab; the 3D panel's tip
CLOSE_SIDEBAR = """(() => { const b = document.querySelector('[data-testid="connection-button"]')
  ?? [...document.querySelectorAll('[role=tab], button')].find(e => e.title === 'Data source');
  if (b) b.click(); return !!b; })()"""
SHOW_PROBLEMS = """(() => { const t = [...document.querySelectorAll('[role=tab], button')]
  .find(e => e.textContent.startsWith('Problems')); if (t) t.click(); return !!t; })()"""
DISMISS_TIPS = (
    """[...document.querySelectorAll('[aria-label="Dismiss"]')].forEach(b => b.click())"""
)
LOADED = "/DURATION\\n\\d/.test(document.body.innerText)"


def screenshot(mcap: Path, out: Path, cache: Path, at_ns: int, settle_s: float,
               size: tuple[int, int]) -> list[str]:  # fmt: skip
    """Writes ``out``; returns the lines of the app's Problems list."""
    site = fetch_bundle(cache)
    server = serve(site, mcap)
    base = f"http://127.0.0.1:{server.server_port}"
    url = (f"{base}/index.html?ds=remote-file&ds.url={base}/run.mcap"
           f"&layoutId=bevsplit&time={rfc3339(at_ns)}")  # fmt: skip
    browser = Chromium(cache / "chromium-profile", size=size)
    try:
        browser.open(url)
        deadline = time.monotonic() + 120
        while not _evaluate(browser, LOADED):
            if time.monotonic() > deadline:
                raise SystemExit(f"foxglove_screenshot: {mcap} did not load in 120 s")
            time.sleep(1)
        _evaluate(browser, SHOW_PROBLEMS)
        time.sleep(1)
        text = _evaluate(browser, "document.body.innerText") or ""
        problems = re.findall(r"^(?:Error|Received|Unsupported|Warning).*$", text, re.M)
        _evaluate(browser, CLOSE_SIDEBAR)
        _evaluate(browser, DISMISS_TIPS)
        time.sleep(settle_s)  # the images decode, the plot's blocks load, the 3D panel draws
        out.parent.mkdir(parents=True, exist_ok=True)
        browser.screenshot(out)
    finally:
        browser.close()
        server.shutdown()
    return problems


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("mcap", type=Path, help="a run's MCAP file (bevsplit report RUN --mcap)")
    p.add_argument("--out", type=Path, default=Path("docs/images/foxglove-studio.png"))
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE,
                   help="where the bundle is kept (default: %(default)s)")  # fmt: skip
    p.add_argument("--at", type=float, default=None,
                   help="seconds after the first /telemetry message (default: its middle one)")  # fmt: skip
    p.add_argument("--settle", type=float, default=20.0, help="seconds to wait before the shot")
    p.add_argument("--size", default="1600x1000", help="the window, WIDTHxHEIGHT")
    a = p.parse_args()
    if not a.mcap.is_file():
        p.error(f"{a.mcap}: no such file")
    if shutil.which("chromium") is None:
        p.error("needs Debian's chromium (scripts/setup.sh installs it)")
    w, h = (int(v) for v in a.size.split("x"))
    at_ns = middle_telemetry_time(a.mcap)
    if a.at is not None:
        with a.mcap.open("rb") as f:
            first = next(make_reader(f).iter_messages(topics=["/telemetry"]))[2].log_time
        at_ns = first + int(a.at * 1e9)
    a.cache.mkdir(parents=True, exist_ok=True)
    problems = screenshot(a.mcap, a.out, a.cache, at_ns, a.settle, (w, h))
    print(f"wrote {a.out} (Foxglove Studio 1.48.0 at {rfc3339(at_ns)})")
    for line in problems:
        print(f"  Foxglove: {line}")


if __name__ == "__main__":
    main()
