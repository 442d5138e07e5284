"""A headless Chromium driven over the Chrome DevTools Protocol (a websocket from Python), for the viewer's test.

It uses the system's ``chromium`` (Debian's package; ``dev.sh`` installs it), never a browser
downloaded at run time. WebGL runs on SwiftShader, Chromium's software renderer, so no GPU or
display is needed. Every wait has a deadline and ends in a clear :class:`BrowserError`.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

#: Where Debian (and most distributions) put the browser.
CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless=new", "--no-sandbox", "--no-first-run", "--no-default-browser-check", "--disable-gpu-sandbox",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--disable-dev-shm-usage",
         "--disable-background-timer-throttling", "--disable-renderer-backgrounding", "--mute-audio")  # fmt: skip


class BrowserError(RuntimeError):
    """The browser did not start, answer or render within its deadline."""


def find_chromium() -> str | None:
    """The path of a Chromium on this machine (``RAEM_CHROMIUM`` first), or None."""
    own = os.environ.get("RAEM_CHROMIUM")
    if own:
        return own
    return next((p for p in map(shutil.which, CANDIDATES) if p), None)


class Chromium:
    """A headless Chromium with one page, ``width`` x ``height`` pixels; a context manager that ends it."""

    def __init__(self, executable: str, *, width: int = 1280, height: int = 800, start_timeout: float = 90.0):
        self.profile = tempfile.mkdtemp(prefix="raem-chromium-")
        args = [executable, *FLAGS, f"--window-size={width},{height}", "--remote-debugging-port=0", f"--user-data-dir={self.profile}", "about:blank"]
        self.log = tempfile.TemporaryFile()  # its chatter (a pipe nobody reads could fill and stall it)
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=self.log)
        self._id = 0
        self.ws = None
        try:
            port = self._port(start_timeout)
            page = self._page_target(port, start_timeout)
            import websocket

            self.ws = websocket.create_connection(page, timeout=start_timeout, suppress_origin=True)
            self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        except BaseException:
            self.close()
            raise

    def _port(self, timeout: float) -> int:
        f = Path(self.profile) / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.log.seek(0)
                err = self.log.read().decode(errors="replace").strip().splitlines()
                raise BrowserError(f"chromium exited with status {self.proc.returncode}: {err[-1] if err else 'no output'}")
            if f.is_file() and f.read_text().strip():
                return int(f.read_text().split()[0])
            time.sleep(0.2)
        raise BrowserError(f"chromium did not open its DevTools port within {timeout:.0f} s")

    @staticmethod
    def _page_target(port: int, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                pages = [t for t in json.loads(r.read()) if t.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
            time.sleep(0.2)
        raise BrowserError(f"chromium showed no page within {timeout:.0f} s")

    def call(self, method: str, **params):
        """One DevTools command; its result (events that arrive meanwhile are dropped)."""
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise BrowserError(f"{method}: {msg['error'].get('message')}")
                return msg.get("result", {})

    def goto(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def add_style(self, css: str) -> None:
        """Add a style sheet to the page shown now (e.g. to hide a toast over the scene)."""
        self.evaluate(f"const s = document.createElement('style'); s.textContent = {json.dumps(css)}; document.head.appendChild(s); true")

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True).get("result", {}).get("value")

    def screenshot(self) -> np.ndarray:
        """The page as uint8 RGB (height, width, 3)."""
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def wait_for(self, check, *, timeout: float, every: float = 2.0, what: str = "the page", keep: Path | None = None) -> np.ndarray:
        """Screenshots every ``every`` s until ``check(image)`` is true; that screenshot, or a BrowserError after
        ``timeout`` s (the last screenshot then saved to ``keep``, when given)."""
        deadline = time.monotonic() + timeout
        while True:
            image = self.screenshot()
            if check(image):
                return image
            if time.monotonic() > deadline:
                if keep is not None:
                    from PIL import Image

                    Image.fromarray(image).save(keep)
                raise BrowserError(f"{what} did not appear within {timeout:.0f} s" + (f" (the last screenshot: {keep})" if keep else ""))
            time.sleep(every)

    def close(self) -> None:
        if self.ws is not None:
            self.ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
