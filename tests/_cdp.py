"""A minimal headless-Chromium driver over the DevTools protocol (websocket-client).

Used by test_report_browser.py.  It starts the system Chromium (Debian's
``chromium``, which .ci/run installs) with software WebGL (SwiftShader), a
fresh profile and every background service off, so that the only requests a
page makes are its own.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")


def find_chromium() -> str | None:
    for c in (os.environ.get("PAR4_CHROMIUM"), *CANDIDATES):
        if c and Path(c).exists():
            return c
    return shutil.which("chromium")


class Chromium:
    """One headless browser with one page; records console errors and requests."""

    FLAGS = (
        "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--disable-default-apps",
        "--metrics-recording-only", "--disable-domain-reliability", "--disable-breakpad",
        "--hide-scrollbars", "--mute-audio", "--window-size=1280,900", "--remote-debugging-port=0",
    )

    def __init__(self, binary: str, profile: Path, timeout: float = 20.0):
        import websocket

        self.profile = Path(profile)
        self.profile.mkdir(parents=True, exist_ok=True)
        self.log = open(self.profile / "chromium.log", "wb")
        self.proc = subprocess.Popen([binary, *self.FLAGS, f"--user-data-dir={self.profile}", "about:blank"],
                                     stdout=self.log, stderr=subprocess.STDOUT)
        port_file = self.profile / "DevToolsActivePort"
        t0 = time.monotonic()
        while not (port_file.exists() and port_file.read_text().strip()):
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                self.close()
                raise RuntimeError(f"chromium did not start; see {self.profile / 'chromium.log'}")
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        while True:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as fh:
                pages = [p for p in json.load(fh) if p.get("type") == "page"]
            if pages or time.monotonic() - t0 > timeout:
                break
            time.sleep(0.05)
        self.ws = websocket.create_connection(pages[0]["webSocketDebuggerUrl"], timeout=timeout,
                                              suppress_origin=True)
        self._id = 0
        self.events: list[dict] = []
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.call(f"{domain}.enable")

    # ---- protocol ------------------------------------------------------------

    def call(self, method: str, **params):
        self._id += 1
        my = self._id
        self.ws.send(json.dumps({"id": my, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == my:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def wait_event(self, method: str, timeout: float = 20.0, since: int = 0) -> dict:
        """The first event ``method`` recorded at or after index ``since``, waiting for it if need be."""
        for e in self.events[since:]:
            if e.get("method") == method:
                return e
        self.ws.settimeout(timeout)
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            msg = json.loads(self.ws.recv())
            self.events.append(msg)
            if msg.get("method") == method:
                return msg
        raise TimeoutError(method)

    def evaluate(self, expression: str, await_promise: bool = False):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=await_promise)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def sleep(self, seconds: float) -> None:
        self.evaluate(f"new Promise(r => setTimeout(r, {1000 * seconds}))", await_promise=True)

    # ---- page ----------------------------------------------------------------

    def open(self, url: str, timeout: float = 30.0) -> None:
        mark = len(self.events)
        self.call("Page.navigate", url=url)
        self.wait_event("Page.loadEventFired", timeout, since=mark)

    def screenshot(self, path: Path, selector: str | None = None) -> bytes:
        clip = None
        if selector:
            self.evaluate(f"document.querySelector({json.dumps(selector)}).scrollIntoView()")
            r = self.evaluate(f"(() => {{ const b = document.querySelector({json.dumps(selector)})"
                              ".getBoundingClientRect(); return [b.x + window.scrollX, b.y + window.scrollY, b.width, b.height]; })()")
            clip = {"x": r[0], "y": r[1], "width": r[2], "height": r[3], "scale": 1}
        params = {"format": "png", **({"clip": clip} if clip else {})}
        data = base64.b64decode(self.call("Page.captureScreenshot", **params)["data"])
        Path(path).write_bytes(data)
        return data

    def console_errors(self) -> list[str]:
        out = []
        for e in self.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
            elif m == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                out.append(d.get("exception", {}).get("description") or d.get("text", "exception"))
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append(p["entry"].get("text", ""))
        return out

    def requests(self) -> list[str]:
        return [e["params"]["request"]["url"] for e in self.events if e.get("method") == "Network.requestWillBeSent"]

    def close(self) -> None:
        try:
            if getattr(self, "ws", None):
                self.ws.close()
        finally:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(5)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(5)
            self.log.close()
