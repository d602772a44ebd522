"""The HTML report in a real browser: headless Chromium, software WebGL, over the DevTools protocol.

Checks that the page logs no error, requests nothing but itself, and that the
3D animation draws non-blank pixels that change between two times.  The
screenshots are kept: in the test's tmp directory and in ``test-artifacts/``
(git-ignored) at the repository root.

Chromium is Debian's ``chromium`` (``.ci/run`` installs it).  Without it the
test skips, except under CI (``CI`` set), where a missing browser fails.
"""

import os
import shutil
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest

from _cdp import Chromium, find_chromium
from par4.control import make_controller
from par4.report import write_report
from par4.simulation import simulate
from par4.simulation.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts" / "report"


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    binary = find_chromium()
    if binary is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs Debian's chromium); CI needs it")
        pytest.skip("no chromium at /usr/bin/chromium (apt-get install chromium); the browser test needs it")
    pytest.importorskip("websocket", reason="the browser test drives Chromium with websocket-client")
    b = Chromium(binary, tmp_path_factory.mktemp("chromium") / "profile")
    yield b
    b.close()


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(BytesIO(png)).convert("RGB"), dtype=float)


def _keep(path: Path) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, ARTIFACTS / path.name)


def test_report_renders_offline_in_chromium(browser, tmp_path):
    runs = {n: simulate(Scenario(controller=make_controller(n)), duration=0.1) for n in ("apd", "nanpd")}
    page = write_report(runs, tmp_path / "report.html")
    url = page.resolve().as_uri()
    browser.open(url)
    for _ in range(100):  # plotly draws after load
        if browser.evaluate("!!window.par4Animation && document.querySelectorAll('#par4-anim canvas').length > 0"):
            break
        browser.sleep(0.1)
    else:
        pytest.fail("the 3D animation did not start")
    ok = browser.evaluate("(() => { const c = document.createElement('canvas');"
                          " return !!(c.getContext('webgl') || c.getContext('experimental-webgl')); })()")
    assert ok, "no WebGL in this Chromium (flags --use-angle=swiftshader --enable-unsafe-swiftshader)"
    assert browser.evaluate("document.querySelectorAll('.par4-fig .main-svg').length") >= 7  # every plot drew

    shots = {}
    for name, t in (("t0", 0.0), ("t1", 0.08)):
        got = browser.evaluate(f"par4Animation.seek({t})")
        assert got == pytest.approx(t, abs=2e-3)
        browser.sleep(0.4)
        path = tmp_path / f"animation_{name}.png"
        shots[name] = _pixels(browser.screenshot(path, "#par4-anim"))
        _keep(path)
    a, b = shots["t0"], shots["t1"]
    assert a.shape == b.shape and a.shape[0] > 300
    drawn = np.any(np.abs(a - 255) > 30, axis=-1).mean()
    assert drawn > 0.01, f"the 3D view is blank ({100 * drawn:.2f} % of pixels drawn)"
    changed = np.any(np.abs(a - b) > 30, axis=-1).mean()
    assert changed > 0.001, f"the robot did not move between t = 0 and 0.08 s ({100 * changed:.3f} % changed)"

    # the controls: play advances, pause stops, the slider seeks, the run selector switches
    browser.evaluate("document.getElementById('par4-anim-speed').value = '0.02';"
                     "par4Animation.seek(0); document.getElementById('par4-anim-play').click()")
    browser.sleep(0.6)
    assert browser.evaluate("par4Animation.frame()") > 0
    browser.evaluate("document.getElementById('par4-anim-play').click()")
    k = browser.evaluate("par4Animation.frame()")
    browser.sleep(0.3)
    assert browser.evaluate("par4Animation.frame()") == k
    browser.evaluate("const s = document.getElementById('par4-anim-slider'); s.value = 10;"
                     "s.dispatchEvent(new Event('input'))")
    assert browser.evaluate("par4Animation.frame()") == 10
    browser.evaluate("const r = document.getElementById('par4-anim-run'); r.value = '1';"
                     "r.dispatchEvent(new Event('change'))")
    assert browser.evaluate("par4Animation.frame()") == 0

    for section in ("summary", "torques", "errors-log", "lyapunov"):
        path = tmp_path / f"section_{section}.png"
        browser.screenshot(path, f"#{section}")
        _keep(path)

    assert browser.console_errors() == []
    other = [u for u in browser.requests() if u != url and not u.startswith(("data:", "blob:"))]
    assert other == [], f"the page made requests: {other[:5]}"
