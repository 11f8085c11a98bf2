"""PNG pictures: valid files that really show what they claim (pixel colours of each drawn element)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from hybridpoint.errors import FileFormatError, PointCloudError
from hybridpoint.visualization import plots as P
from hybridpoint.visualization.viewer import show


def box_surface(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points on the surface of a 2 x 1.5 x 1 box (a face per point, uniform on it)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1.0, 1.0, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
    return p * np.array([1.0, 0.75, 0.5])


def rigid(angle: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ref, src and T_ref_src with ref == T(src) exactly."""
    ref = box_surface(2000)
    T = rigid(0.6, (0.8, 0.3, 0.2))
    src = (ref - T[:3, 3]) @ T[:3, :3]  # inverse map, so that apply_transform(T, src) == ref
    return ref, src, T


def rgb(hex_color: str) -> np.ndarray:
    return np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)], dtype=float)


def read_png(path: Path) -> np.ndarray:
    """(H, W, 3) float RGB in 0..255; imread fails on anything that is not a valid PNG."""
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(path)
    return img[..., :3].astype(float) * 255.0


def count_color(img: np.ndarray, hex_color: str, tol: float = 12.0) -> int:
    """Pixels within ``tol`` (max abs channel difference, 0..255) of a colour.

    The PNG is lossless and markers are flat (no depth shading), so fully covered pixels have the exact colour;
    12 only absorbs the 8-bit rounding of the RGBA float round trip. Antialiased edge pixels are blended with
    the white background and do not count, which is why the thresholds below ask for tens of pixels, not one.
    """
    return int((np.abs(img - rgb(hex_color)).max(axis=-1) <= tol).sum())


LEGEND_HANDLE_PX = 60  # a legend handle (marker or line sample) covers ~20-30 fully coloured pixels


def assert_valid_png(path: Path, returned: Path) -> np.ndarray:
    assert Path(returned) == path and path.is_file()
    assert 0 < path.stat().st_size < 1_000_000
    assert not list(path.parent.glob(".*.tmp")), "temporary file left behind"
    return read_png(path)


WHITE = "#ffffff"


def blend(top: str, bottom: str, alpha: float) -> str:
    """The colour of ``top`` drawn with ``alpha`` over ``bottom``, as hex."""
    mixed = alpha * rgb(top) + (1 - alpha) * rgb(bottom)
    return "#" + "".join(f"{int(round(v)):02x}" for v in mixed)


def src_pixels(img: np.ndarray) -> int:
    """Pixels of the semi-transparent src: over white, or over the ref drawn under it."""
    return count_color(img, blend(P.SRC_COLOR, WHITE, P.SRC_ALPHA)) + count_color(
        img, blend(P.SRC_COLOR, P.REF_COLOR, P.SRC_ALPHA))


def flat_scene(n: int = 3000, seed: int = 0) -> np.ndarray:
    """(n, 3) points of a 100 m x 50 m x 3 m "street": ground plus two long walls."""
    rng = np.random.default_rng(seed)
    p = rng.uniform([-50, -25, 0], [50, 25, 3], (n, 3))
    p[: n // 2, 2] = 0.0
    p[n // 2 :, 1] = np.where(rng.random(n - n // 2) < 0.5, -25.0, 25.0)
    return p


def test_alignment_shows_both_clouds(tmp_path, pair):
    ref, src, T = pair
    out = tmp_path / "sub" / "align.png"  # parent folder is created
    img = assert_valid_png(out, P.plot_alignment(ref, src, T, out, title="box", gt_transform=T))
    assert img.shape[1] > 2 * img.shape[0]  # three panels side by side
    assert count_color(img, P.REF_COLOR) > 50
    assert src_pixels(img) > 50
    assert count_color(img, P.OUTLIER_COLOR) == 0  # the detector is not trivially true: red is not drawn


@pytest.mark.parametrize("scene", ["box", "flat"])
def test_alignment_after_panel_applies_transform(tmp_path, pair, scene):
    """ref == T(src) exactly and the semi-transparent src is drawn over the opaque ref with the same markers: in
    the "after" panel src covers every ref pixel (no pure gold left, the blend everywhere) when T is applied in
    the right direction, and ref is under src; with the identity or T^-1 pure gold shows. In 3D (box) and in the
    top-down view (flat street)."""
    ref, src, T = pair
    if scene == "flat":
        ref = flat_scene()
        src = (ref - T[:3, 3]) @ T[:3, :3]
        assert P.is_flat([ref]) and not P.is_flat([pair[0]])
    over_ref = blend(P.SRC_COLOR, P.REF_COLOR, P.SRC_ALPHA)
    for estimate, hidden in ((T, True), (np.eye(4), False), (np.linalg.inv(T), False)):
        img = read_png(P.plot_alignment(ref, src, estimate, tmp_path / "a.png"))
        half = img.shape[1] // 2  # two panels: [before | after]
        assert count_color(img[:, :half], P.REF_COLOR) > 500
        assert src_pixels(img[:, half:]) > 500
        gold_after = count_color(img[:, half:], P.REF_COLOR)
        assert (gold_after == 0) if hidden else (gold_after > 500), (estimate, gold_after)
        if hidden:  # src drawn over ref: the blend, not pure src on ref or ref on src
            assert count_color(img[:, half:], over_ref) > 500


def test_top_down_view_has_equal_aspect(tmp_path, monkeypatch):
    """The flat 100 m x 50 m scene is drawn from above on 2D axes whose box has the data's width / height."""
    figures = _captured_figures(monkeypatch)
    P.plot_alignment(flat_scene(), flat_scene(), np.eye(4), tmp_path / "a.png")
    fig = figures[0]
    fig.canvas.draw()
    for ax in fig.axes:
        assert ax.name != "3d" and ax.get_aspect() == 1.0
        box = ax.get_window_extent()
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert (box.width / box.height) == pytest.approx((x1 - x0) / (y1 - y0), rel=0.02)
        assert (x1 - x0) / (y1 - y0) == pytest.approx(106 / 56, rel=0.02)  # 100 x 50 m plus 3 m margins


def _captured_figures(monkeypatch) -> list:
    figures = []
    real_save = P._save

    def save(fig, path):
        figures.append(fig)
        return real_save(fig, path)

    monkeypatch.setattr(P, "_save", save)
    return figures


def _titles(fig) -> list[str]:
    titles = [fig._suptitle.get_text()] if fig._suptitle is not None else []
    return titles + [ax.get_title() for ax in fig.axes if ax.get_title()]


@pytest.mark.parametrize("scene", ["box", "flat"])
def test_titles_name_the_files_and_are_not_clipped(tmp_path, pair, monkeypatch, scene):
    ref, src, T = pair
    if scene == "flat":
        ref, src = flat_scene(), flat_scene(seed=1)
    figures = _captured_figures(monkeypatch)
    names = dict(ref_name="scan_ref.ply", src_name="scan_src.ply")
    paths = [P.plot_alignment(ref, src, T, tmp_path / "a.png", **names),
             P.plot_correspondences(ref, src, ref[:50], src[:50], tmp_path / "c.png", **names),
             P.plot_nodes(ref, ref[:40], 10, tmp_path / "n.png", title="scan_ref.ply")]
    alignment, corr, nodes = (_titles(f) for f in figures)
    assert alignment[0] == "scan_src.ply → scan_ref.ply"
    assert "scan_src.ply → scan_ref.ply" in corr[0] and corr[0].startswith("correspondences")
    assert nodes[0].startswith("scan_ref.ply: 10 salient + 30 non-salient nodes")
    legend = [t.get_text() for t in figures[0].axes[0].get_legend().get_texts()]
    assert legend == ["ref: scan_ref.ply", "src: scan_src.ply"]
    for fig, path in zip(figures, paths):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        height = fig.bbox.height
        for text in [fig._suptitle] + [ax.title for ax in fig.axes]:
            if text is not None and text.get_text():
                box = text.get_window_extent(renderer)
                assert box.y1 <= height and box.y0 >= 0, (path.name, text.get_text(), box, height)
        img = read_png(path)
        assert img[:2].min() > 250, f"{path.name}: something is cut at the top edge"


def test_correspondences_inliers_green_outliers_red(tmp_path, pair):
    ref, src, T = pair
    rng = np.random.default_rng(1)
    idx = rng.choice(len(ref), 400, replace=False)
    mask = np.arange(400) < 280  # 70 % inliers: true pairs; outliers: random src points
    src_corr = src[idx].copy()
    src_corr[~mask] = src[rng.choice(len(src), (~mask).sum())]
    out = tmp_path / "corr.png"
    img = assert_valid_png(out, P.plot_correspondences(ref, src, ref[idx], src_corr, out, inlier_mask=mask,
                                                       transform=T))
    # 200: the 400 lines drawn over the clouds hide part of them (a cloud not drawn gives 0)
    assert count_color(img, P.REF_COLOR) > 200 and count_color(img, P.SRC_COLOR) > 200
    assert count_color(img, P.INLIER_COLOR) > 300 and count_color(img, P.OUTLIER_COLOR) > 300

    only_inliers = read_png(P.plot_correspondences(ref, src, ref[idx], src[idx], tmp_path / "in.png",
                                                   inlier_mask=np.ones(400, bool), transform=T, offset=3.0))
    assert count_color(only_inliers, P.INLIER_COLOR) > 300
    # no outlier line: the only red is the legend handle of "outliers: 0" (~25 px; with outliers: >2000 px)
    assert count_color(only_inliers, P.OUTLIER_COLOR) < LEGEND_HANDLE_PX


def test_subsample_lines_keeps_ratio():
    mask = np.arange(1000) < 700
    keep = P.subsample_lines(mask, 300)
    assert len(keep) == 300 and len(np.unique(keep)) == 300
    assert mask[keep].sum() == 210  # 70 % of 300, exactly
    assert np.array_equal(P.subsample_lines(mask[:50], 300), np.arange(50))


def test_subsample_is_seeded_subset():
    pts = np.random.default_rng(0).normal(size=(50_000, 3))
    a, b = P.subsample(pts, 1000), P.subsample(pts, 1000)
    assert a.shape == (1000, 3) and np.array_equal(a, b)
    rows = {tuple(r) for r in pts}
    assert all(tuple(r) in rows for r in a)
    assert P.subsample(pts[:10], 1000) is not None and len(P.subsample(pts[:10], 1000)) == 10


def test_nodes_salient_red_non_salient_blue(tmp_path, pair):
    ref = pair[0]
    nodes = box_surface(120, seed=3)
    out = tmp_path / "nodes.png"
    img = assert_valid_png(out, P.plot_nodes(ref, nodes, 40, out, title="nodes"))
    assert count_color(img, P.CLOUD_GREY) > 300
    assert count_color(img, P.SALIENT_COLOR) > 300
    assert count_color(img, P.NON_SALIENT_COLOR) > 300
    none_salient = read_png(P.plot_nodes(ref, nodes, 0, tmp_path / "n0.png"))
    # 0 salient nodes: only the legend handle of "salient nodes: 0" is red (~20 px; with 40 nodes: ~800 px)
    assert count_color(none_salient, P.SALIENT_COLOR) < LEGEND_HANDLE_PX


def test_big_cloud_is_subsampled_and_small(tmp_path):
    big = np.random.default_rng(0).normal(size=(300_000, 3))
    out = tmp_path / "big.png"
    assert_valid_png(out, P.plot_alignment(big, big, np.eye(4), out))


def test_training_curves_from_dict_json_csv(tmp_path):
    hist = {"step": [0, 10, 20, 30], "loss": [3.0, 2.0, 1.5, 1.2], "coarse_loss": [1.0, 0.8, 0.7, 0.6],
            "recall": [0.1, None, 0.5, 0.7]}
    out = tmp_path / "curves.png"
    img = assert_valid_png(out, P.plot_training_curves(hist, out))
    assert count_color(img, "#1f5fd0") > 30  # the curves are drawn

    (tmp_path / "h.json").write_text(json.dumps(hist))
    recs = [{k: v[i] for k, v in hist.items()} for i in range(4)]
    (tmp_path / "h_records.json").write_text(json.dumps(recs))
    (tmp_path / "h.jsonl").write_text("\n".join(json.dumps(r) for r in recs))
    (tmp_path / "h.csv").write_text("epoch,loss,recall,tag\n1,2.5,0.2,a\n2,2.0,,b\n3,1.0,0.6,c\n")
    assert_valid_png(tmp_path / "csv.png", P.plot_training_curves(tmp_path / "h.csv", tmp_path / "csv.png"))
    for name in ("h.json", "h_records.json", "h.jsonl"):  # same columns whatever the file layout
        cols = P.load_history(tmp_path / name)
        assert list(cols) == list(hist)
        np.testing.assert_array_equal(cols["recall"], [0.1, np.nan, 0.5, 0.7])

    cols = P.load_history(tmp_path / "h.csv")
    assert sorted(cols) == ["epoch", "loss", "recall"]  # the non-numeric 'tag' column is dropped
    np.testing.assert_array_equal(cols["recall"], [0.2, np.nan, 0.6])


def test_training_curves_bad_input(tmp_path):
    with pytest.raises(FileFormatError, match="does not exist"):
        P.plot_training_curves(tmp_path / "missing.json", tmp_path / "x.png")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(FileFormatError, match="cannot read"):
        P.plot_training_curves(tmp_path / "bad.json", tmp_path / "x.png")
    (tmp_path / "h.txt").write_text("1,2")
    with pytest.raises(FileFormatError, match=r"\.json, \.jsonl or \.csv"):
        P.plot_training_curves(tmp_path / "h.txt", tmp_path / "x.png")
    with pytest.raises(FileFormatError, match="no numeric series"):
        P.plot_training_curves({"step": [1, 2]}, tmp_path / "x.png")


def test_input_validation(tmp_path, pair):
    ref, src, T = pair
    with pytest.raises(PointCloudError, match=r"shape \(N, 3\)"):
        P.plot_alignment(ref[:, :2], src, T, tmp_path / "a.png")
    bad = src.copy()
    bad[3, 1] = np.nan
    with pytest.raises(PointCloudError, match="NaN"):
        P.plot_alignment(ref, bad, T, tmp_path / "a.png")
    with pytest.raises(PointCloudError, match="empty"):
        P.plot_alignment(ref[:0], src, T, tmp_path / "a.png")
    with pytest.raises(PointCloudError, match=r"\(4, 4\)"):
        P.plot_alignment(ref, src, T[:3], tmp_path / "a.png")
    with pytest.raises(PointCloudError, match="inlier_mask"):
        P.plot_correspondences(ref, src, ref[:5], src[:5], tmp_path / "c.png", inlier_mask=np.ones(4, bool))
    with pytest.raises(PointCloudError, match="num_salient"):
        P.plot_nodes(ref, ref[:5], 6, tmp_path / "n.png")
    with pytest.raises(FileFormatError, match="directory"):
        P.plot_alignment(ref, src, T, tmp_path)
    assert not list(tmp_path.glob("*.png"))


def test_viewer_without_open3d(monkeypatch, pair):
    import sys

    from hybridpoint.errors import HybridPointError

    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    with pytest.raises(HybridPointError, match="Open3D is not installed"):
        show(*pair)
