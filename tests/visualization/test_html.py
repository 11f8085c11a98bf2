"""Interactive HTML: self-contained (no CDN), the expected traces, and a real headless-browser render."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from hybridpoint.errors import HybridPointError, PointCloudError
from hybridpoint.visualization import plots as P
from hybridpoint.visualization.html import SALIENT_NODE_COLOR, figure, scene_layout, write_html
from tests.visualization.test_plots import box_surface, count_color, read_png, rigid

pytest.importorskip("plotly", reason="plotly (the [html] extra) is not installed")

CHROMIUM = Path("/usr/bin/chromium")
# --use-angle=swiftshader --enable-unsafe-swiftshader: CPU WebGL (scatter3d needs WebGL). Without them Chromium
# still falls back to SwiftShader today but warns that this fallback is deprecated; --use-gl=swiftshader gives
# no WebGL at all (blank plot).
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--enable-logging=stderr", "--v=0", "--window-size=1000,800", "--virtual-time-budget=5000",
]
# Chromium logs every console message as "INFO:CONSOLE...", whatever its level, so console.error calls are
# tagged by a probe script injected into a copy of the page; uncaught exceptions are logged as "Uncaught ...".
PROBE = ("<script>(function(){var e=console.error;console.error=function(){"
         "console.log('HP_CONSOLE_ERROR '+Array.prototype.map.call(arguments,String).join(' '));"
         "return e.apply(console,arguments);};window.addEventListener('unhandledrejection',function(ev){"
         "console.log('HP_CONSOLE_ERROR unhandled rejection '+ev.reason);});})();</script>")


def page_errors(stderr: str) -> list[str]:
    """Console lines of the page that report an error (uncaught exception or console.error)."""
    return [line for line in stderr.splitlines()
            if "CONSOLE" in line and ("Uncaught" in line or "HP_CONSOLE_ERROR" in line)]


def render(html: Path, tmp: Path) -> tuple[np.ndarray, str, float]:
    """Screenshot of ``html`` (with the error probe injected) in headless Chromium: (RGB image, stderr, seconds)."""
    page = tmp / f"probe_{html.name}"
    text = html.read_text(encoding="utf-8")
    page.write_text(text.replace("<head>", "<head>" + PROBE, 1) if "<head>" in text else PROBE + text,
                    encoding="utf-8")
    shot = tmp / f"{html.stem}.png"
    cmd = [str(CHROMIUM), *CHROMIUM_FLAGS, f"--user-data-dir={tmp / 'chromium-profile'}",
           f"--screenshot={shot}", page.resolve().as_uri()]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # own process group, so a hang can be killed whole
    try:
        _, stderr = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("headless chromium did not finish within 90 s")
    seconds = time.perf_counter() - start
    assert proc.returncode == 0, stderr[-2000:]
    assert shot.is_file(), f"no screenshot written; stderr tail: {stderr[-2000:]}"
    return read_png(shot), stderr, seconds


@pytest.fixture(scope="module")
def result() -> dict:
    ref = box_surface(3000)
    T = rigid(0.6, (0.8, 0.3, 0.2))
    src = (ref - T[:3, 3]) @ T[:3, :3] + np.random.default_rng(5).normal(0, 0.005, ref.shape)
    idx = np.random.default_rng(2).choice(len(ref), 200, replace=False)
    mask = np.arange(200) < 150
    src_corr = src[idx].copy()
    src_corr[~mask] = src[np.random.default_rng(3).choice(len(src), 50)]
    return dict(ref=ref, src=src, transform=T, ref_corr=ref[idx], src_corr=src_corr, inlier_mask=mask,
                ref_nodes=ref[:60], src_nodes=src[:50], ref_num_salient=20, src_num_salient=15)


@pytest.fixture(scope="module")
def page(result, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("html") / "result.html"
    assert write_html(path, **result, title="box pair") == path
    return path


def test_html_is_self_contained_with_all_traces(page):
    text = page.read_text(encoding="utf-8")
    assert not re.search(r"<script[^>]*\bsrc\s*=", text), "page loads an external script"
    assert '<script src="http' not in text
    assert "Plotly.newPlot" in text and len(text) > 3_000_000  # plotly.js itself is embedded
    for name in ("ref", "src before", "src after", "inliers before", "outliers before", "inliers after",
                 "outliers after", "ref salient nodes", "ref non-salient nodes", "src salient nodes before",
                 "src salient nodes after", "src non-salient nodes after"):
        assert f'"name":"{name}"' in text, name
    assert '"label":"before"' in text and '"label":"after"' in text  # the before/after buttons
    assert "150 inliers \\u002f 200 correspondences (75.0%)" in text  # plotly escapes "/" in JSON strings
    assert not list(page.parent.glob(".*.tmp"))


def test_opens_on_the_aligned_clouds_only(result):
    """At first only ref and the moved src are drawn; correspondences and nodes wait in the legend
    (legendonly), the "before" traces are off; the buttons keep that split; outliers and salient nodes differ."""
    fig = figure(**result, title="box pair")
    visible = {tr.name: tr.visible for tr in fig.data}
    assert visible["ref"] is True and visible["src after"] is True and visible["src before"] is False
    for name in ("inliers after", "outliers after", "ref salient nodes", "ref non-salient nodes",
                 "src salient nodes after", "src non-salient nodes after"):
        assert visible[name] == "legendonly", name
    assert all(v is False for n, v in visible.items() if n.endswith("before") and n != "src before")
    after, before = (b.args[0]["visible"] for b in fig.layout.updatemenus[0].buttons)
    assert after == [visible[tr.name] for tr in fig.data]
    names = [tr.name for tr in fig.data]
    assert before[names.index("src before")] is True and before[names.index("outliers before")] == "legendonly"
    assert before[names.index("src after")] is False and before[names.index("ref")] is True
    colors = {tr.name: (tr.line.color if tr.mode == "lines" else tr.marker.color) for tr in fig.data}
    assert colors["outliers after"] == P.OUTLIER_COLOR and colors["ref salient nodes"] == SALIENT_NODE_COLOR
    assert SALIENT_NODE_COLOR != P.OUTLIER_COLOR
    assert fig.data[names.index("src after")].opacity < 1 and fig.data[names.index("ref")].opacity == 1


def test_camera_fitted_to_the_scene():
    """Equal aspect (ratios of the data extents); a flat street is looked at from above, a room obliquely; the
    eye backs off with the scene box's size."""
    street = np.random.default_rng(0).uniform([-80, -70, 0], [80, 70, 6], (500, 3))
    room = np.random.default_rng(0).uniform([0, 0, 0], [3, 2.5, 4], (500, 3))
    flat, box = scene_layout([street]), scene_layout([room])
    ratio = flat["aspectratio"]
    assert max(ratio.values()) == 1.0 and ratio["y"] == pytest.approx(140 / 160, rel=0.05)
    assert ratio["z"] == pytest.approx(6 / 160, rel=0.1)
    eye = np.array([flat["camera"]["eye"][k] for k in "xyz"])
    assert eye[2] > 2 * abs(eye[1]) and eye[0] == 0  # from above
    eye_box = np.array([box["camera"]["eye"][k] for k in "xyz"])
    assert eye_box[2] < max(abs(eye_box[0]), abs(eye_box[1]))  # oblique
    assert np.linalg.norm(eye) < np.linalg.norm(eye_box) + 0.2  # no farther for the flat box
    assert box["aspectmode"] == flat["aspectmode"] == "manual"


def test_html_subsamples_and_rounds(tmp_path):
    big = np.random.default_rng(0).normal(size=(200_000, 3))
    small_path, big_path = tmp_path / "small.html", tmp_path / "big.html"
    write_html(small_path, big[:2000], big[:2000], np.eye(4), max_points=2000)
    write_html(big_path, big, big, np.eye(4), max_points=2000)
    # 3 traces x 2000 points x 3 float32 in base64 either way: the 200k-point input is not written in full
    assert abs(big_path.stat().st_size - small_path.stat().st_size) < 1000
    # line segments: plain JSON lists, rounded to 4 decimals, with null (None) between segments
    corr = big[:10]
    write_html(tmp_path / "c.html", big[:100], big[:100], np.eye(4), corr, corr + 1 / 3)
    m = re.search(r'"name":"correspondences after","x":\[([^\]]*)\]', (tmp_path / "c.html").read_text())
    values = m.group(1).split(",")
    assert len(values) == 30 and values[2::3] == ["null"] * 10
    np.testing.assert_allclose([float(v) for v in values[1::3]], np.round(corr[:, 0] + 1 / 3, 4), atol=0)


def test_html_bad_input(tmp_path, result):
    with pytest.raises(HybridPointError, match="together"):
        write_html(tmp_path / "x.html", result["ref"], result["src"], result["transform"], ref_corr=result["ref"])
    with pytest.raises(PointCloudError, match="num_salient"):
        write_html(tmp_path / "x.html", result["ref"], result["src"], result["transform"],
                   ref_nodes=result["ref_nodes"], ref_num_salient=61)
    assert not list(tmp_path.iterdir())


needs_chromium = pytest.mark.skipif(not CHROMIUM.exists(),
                                    reason="/usr/bin/chromium is absent (apt-get install -y chromium)")


@needs_chromium
def test_error_probe_catches_page_errors(tmp_path):
    """The console check can fail: a page with a thrown error and a console.error call is caught."""
    bad = tmp_path / "bad.html"
    bad.write_text("<html><head></head><body style='background:#f0a000'><script>console.error('deliberate');"
                   "undefinedFunction();</script></body></html>")
    img, stderr, _ = render(bad, tmp_path)
    errors = page_errors(stderr)
    assert any("Uncaught ReferenceError" in e for e in errors), stderr[-2000:]
    assert any("HP_CONSOLE_ERROR deliberate" in e for e in errors), stderr[-2000:]
    assert count_color(img, P.REF_COLOR) > 0.9 * img.shape[0] * img.shape[1]


@needs_chromium
def test_html_renders_in_headless_chromium(page, tmp_path):
    img, stderr, seconds = render(page, tmp_path)
    assert page_errors(stderr) == [], page_errors(stderr)
    # The page opens on "after": ref (gold) and src mapped by T (blue, semi-transparent) drawn by WebGL, the
    # correspondences off. Only the plot area left of the legend (x < 760 px at 1000 px width) is counted, so
    # legend markers (~90 px each) cannot satisfy the check; a rendered cloud gives thousands of pixels.
    plot = img[:, :760].astype(float)
    red, green, blue = plot[..., 0], plot[..., 1], plot[..., 2]
    assert count_color(plot, P.REF_COLOR, tol=40) > 1000, "ref cloud not visible in the browser"
    assert ((blue > red + 60) & (blue > green + 30)).sum() > 1000, "src cloud not visible in the browser"
    assert count_color(plot, P.OUTLIER_COLOR, tol=40) < 100, "outlier lines are on at first"
    print(f"headless chromium render: {seconds:.1f} s")
