"""The report in a real browser: headless Chromium (Debian's ``chromium``) opens the page from a
file with every network request sent to a closed loopback port, runs its JavaScript, and the test
checks that the page rendered: no JavaScript error and no console.error (a hook added to a copy of
the page records them into the DOM, and Chromium's own console log is read too), every plot div
drawn by plotly (``js-plotly-plot`` with its ``main-svg``), the 3-D scenes present.  The screenshot
is kept as a test artefact: ``test-artifacts/report.png`` (override with ``HPGM_TEST_ARTIFACTS``).

Without Chromium the tests skip and say how to get it (``scripts/install_chromium``, which
``.ci/run`` calls on a fresh machine).
"""
from __future__ import annotations

import os
import pathlib
import re
import shutil
import subprocess
import tempfile

import pytest

pytest.importorskip("plotly")

from report_fixtures import small_run, track_documents  # noqa: E402

from hpgm_ros.analysis.report import write_report  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
ARTIFACTS = pathlib.Path(os.environ.get("HPGM_TEST_ARTIFACTS", REPO / "test-artifacts"))


def _chromium() -> str | None:
    for exe in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(exe)
        if path:
            return path
    return None


CHROMIUM = _chromium()
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="no headless Chromium on PATH: run scripts/install_chromium (Debian's chromium package; "
                             ".ci/run does it), then the browser test runs")

#: Records uncaught errors, rejected promises and console.error calls into the DOM.
_HOOK = """<script>(function(){var log=[];function add(m){log.push(String(m));var e=document.getElementById(
'hpgm-errors');if(e){e.textContent=JSON.stringify(log);}}window.addEventListener('error',function(ev){add('error: '
+ev.message);});window.addEventListener('unhandledrejection',function(ev){add('rejection: '+ev.reason);});
var ce=console.error;console.error=function(){add('console.error: '+Array.prototype.join.call(arguments,' '));
return ce.apply(console,arguments);};document.addEventListener('DOMContentLoaded',function(){var d=document.
createElement('pre');d.id='hpgm-errors';d.textContent=JSON.stringify(log);document.body.appendChild(d);});})();
</script>"""


def run_chromium(page: pathlib.Path, *, screenshot: pathlib.Path | None = None, budget_ms: int = 15000):
    """Open ``page`` (a copy with the error hook) headless; returns ``(dom, errors, console_log)``."""
    with tempfile.TemporaryDirectory() as tmp:
        hooked = pathlib.Path(tmp) / page.name
        text = page.read_text(encoding="utf-8")
        hooked.write_text(text.replace("<head>", "<head>" + _HOOK, 1), encoding="utf-8")
        base = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
                "--use-angle=swiftshader", "--disable-dev-shm-usage", f"--user-data-dir={tmp}/profile", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-default-apps", "--disable-extensions", "--proxy-server=127.0.0.1:9",
                "--proxy-bypass-list=<-loopback>", "--hide-scrollbars", "--window-size=1400,2200",
                f"--virtual-time-budget={budget_ms}", "--enable-logging=stderr", "--v=0"]
        env = dict(os.environ, HOME=tmp)
        shot = []
        if screenshot is not None:
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            shot = [f"--screenshot={screenshot}"]
        r = subprocess.run([*base, "--dump-dom", *shot, hooked.as_uri()], capture_output=True, text=True, timeout=600,
                           env=env)
        dom, log = r.stdout, r.stderr
    m = re.search(r'<pre id="hpgm-errors">(.*?)</pre>', dom, re.S)
    errors = m.group(1) if m else None
    console = [ln for ln in log.splitlines() if ":CONSOLE" in ln]
    return dom, errors, console


def test_broken_page_is_caught(tmp_path):
    """The checks can fail: a page whose script throws and logs an error is reported as such."""
    page = tmp_path / "broken.html"
    page.write_text("<!DOCTYPE html><html><head></head><body><div class='js-plotly-plot'></div><script>"
                    "console.error('drawn wrong'); undefinedFunction();</script></body></html>")
    dom, errors, console = run_chromium(page, budget_ms=2000)
    assert errors is not None and "drawn wrong" in errors and "undefinedFunction" in errors
    assert any("Uncaught ReferenceError" in ln for ln in console)
    assert "main-svg" not in dom


def test_report_renders_in_chromium(tmp_path):
    path = tmp_path / "run.json"
    import json

    path.write_text(json.dumps(small_run()))
    track, mix = track_documents(tmp_path)
    out = tmp_path / "report.html"
    info = write_report([str(path), track, mix], str(out))
    shot = ARTIFACTS / "report.png"
    dom, errors, console = run_chromium(out, screenshot=shot)
    assert errors == "[]", f"JavaScript errors in the page: {errors}"
    uncaught = [ln for ln in console if "Uncaught" in ln or "Error" in ln]
    assert not uncaught, uncaught
    # every figure drawn by plotly: its div became a js-plotly-plot with the SVG layer inside
    n_plots = len(re.findall(r'class="[^"]*js-plotly-plot', dom))
    assert n_plots == info["figures"] >= 8, (n_plots, info)
    assert dom.count('class="main-svg"') >= info["figures"]
    # every 3-D scene got its WebGL canvas, and plotly's no-WebGL message is not on the page
    assert dom.count("<canvas") == info["scenes"] >= 8, (dom.count("<canvas"), info)
    assert "WebGL is not supported" not in re.sub(r"<script.*?</script>", "", dom, flags=re.S)
    assert shot.is_file() and shot.stat().st_size > 20_000
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    assert img.shape[0] >= 1000 and img[..., :3].std() > 0.05     # not a blank page
