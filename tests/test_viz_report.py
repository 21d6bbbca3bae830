"""The HTML report in a real headless browser (Debian's ``chromium``): it loads, every image decodes, it is not blank.

The page itself has no script; the test loads a copy with a small probe
script appended that, on ``load``, writes each image's decode state and
natural size and the browser's list of fetched resources into the DOM, which
``--dump-dom`` prints. A second run takes a screenshot at a laptop's
1366×900. Skipped (with the reason) only when chromium is not installed.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from test_viz import make_docking_run, make_pendulum_run

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")

_PROBE = """<script>
window.addEventListener('load', function () {
  var imgs = Array.prototype.map.call(document.images, function (im) {
    return {complete: im.complete, w: im.naturalWidth, h: im.naturalHeight, src: im.src.slice(0, 30)};
  });
  var res = performance.getEntriesByType('resource').map(function (r) { return r.name; });
  var el = document.createElement('pre');
  el.id = 'xai-probe';
  el.textContent = JSON.stringify({images: imgs, resources: res, title: document.title});
  document.body.appendChild(el);
});
</script>"""


def _chromium(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
           f"--user-data-dir={tmp / 'profile'}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module", params=["pendulum", "docking"])
def report(request, tmp_path_factory):
    from xaiframe.viz import load_run, write_report
    from xaiframe_envs import scenes

    tmp = tmp_path_factory.mktemp("report")
    if request.param == "pendulum":
        rv = load_run(make_pendulum_run(tmp / "run", steps=16), draw_scene=scenes.draw_pendulum,
                      feature_groups=scenes.PENDULUM_GROUPS)
    else:
        rv = load_run(make_docking_run(tmp / "run", steps=16), draw_scene=scenes.draw_docking,
                      feature_groups=scenes.DOCKING_GROUPS)
    return write_report(rv, tmp / "report.html", dpi=60, progress=False), tmp


def test_report_loads_and_every_image_decodes(report):
    path, tmp = report
    n_img = len(re.findall(r"<img ", path.read_text()))
    probe = tmp / "probe.html"
    probe.write_text(path.read_text().replace("</body>", _PROBE + "</body>"))
    out = _chromium(tmp, "--virtual-time-budget=10000", "--dump-dom", probe.as_uri())
    m = re.search(r'<pre id="xai-probe">(.*?)</pre>', out.stdout, re.S)
    assert m, f"the page did not finish loading; chromium said: {out.stderr[-2000:]}"
    import html

    data = json.loads(html.unescape(m.group(1)))
    assert data["title"].startswith("xaiframe report")
    assert len(data["images"]) == n_img >= 8
    for im in data["images"]:
        assert im["complete"] and im["w"] > 0 and im["h"] > 0, f"image failed to decode: {im}"
        assert im["src"].startswith(("data:image/png;base64,", "data:image/gif;base64,"))
    # nothing was fetched: every image is embedded, no style sheet or font comes from elsewhere
    assert data["resources"] == []


def test_report_screenshot_is_not_blank(report):
    from PIL import Image

    path, tmp = report
    shot = tmp / "shot.png"
    out = _chromium(tmp, "--screenshot=" + str(shot), "--window-size=1366,900", path.as_uri())
    assert shot.is_file(), f"no screenshot; chromium said: {out.stderr[-2000:]}"
    with Image.open(shot) as im:
        assert im.size == (1366, 900)
        rgb = np.asarray(im.convert("RGB"), dtype=np.int16)
    assert rgb.std() > 10
    dark = (rgb.sum(axis=2) < 200).mean()
    assert 0.002 < dark < 0.5, f"{dark:.1%} dark pixels: the page looks blank or broken"
