"""LGR's inlier test (one float64 GEMM, in cache-sized blocks) and its exp of the log assignment."""

from __future__ import annotations

import torch

from hybridpoint.config import get_config
from hybridpoint.geometry import apply_transform
from hybridpoint.registration import lgr


def _transforms(h: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(h, 3, 3, generator=g))
    T = torch.eye(4).repeat(h, 1, 1)
    T[:, :3, :3] = q * torch.sign(torch.det(q)).view(-1, 1, 1)
    T[:, :3, 3] = torch.randn(h, 3, generator=g) * 0.05
    return T


def _direct(ref: torch.Tensor, src: torch.Tensor, T: torch.Tensor, radius: float) -> torch.Tensor:
    """(h, V) residual < radius, the residuals computed directly in float64."""
    return torch.linalg.norm(ref.double() - apply_transform(src.double().unsqueeze(0), T.double()), dim=2) < radius


def test_inlier_counts_in_blocks_are_the_direct_residuals(monkeypatch):
    g = torch.Generator().manual_seed(1)
    src = torch.randn(700, 3, generator=g) + torch.tensor([40.0, -25.0, 3.0])  # far from the origin (LiDAR)
    ref = src + torch.randn(700, 3, generator=g) * 0.05
    T = _transforms(37)
    T[:2] = torch.eye(4)
    T[1, :3, 3] = 0.03  # two hypotheses near the truth, 35 far from it
    monkeypatch.setattr(lgr, "_CACHE_FLOATS", 2 * 700 * 5)  # blocks of 5 hypotheses (and a last one of 2)
    counts = lgr._InlierTest(ref, src, 0.1).counts(T)
    assert torch.equal(counts, _direct(ref, src, T, 0.1).sum(1))
    assert 0 < int(counts[1]) < int(counts[0]) < 700  # the radius splits them


def test_inlier_test_decides_residuals_a_micrometre_from_the_radius():
    """The expanded squared residual keeps float64 precision: residuals 1e-6 m on either side of the radius."""
    g = torch.Generator().manual_seed(3)
    src = (torch.rand(400, 3, generator=g, dtype=torch.float64) - 0.5) * 6.0
    directions = torch.nn.functional.normalize(torch.randn(400, 3, generator=g, dtype=torch.float64), dim=1)
    offsets = torch.where(torch.arange(400) % 2 == 0, 0.1 - 1e-6, 0.1 + 1e-6).to(torch.float64)
    T = _transforms(3).double()
    ref = apply_transform(src, T[1]) + directions * offsets.unsqueeze(1)
    inside = lgr._InlierTest(ref, src, 0.1)(T)[1]
    assert torch.equal(inside, torch.arange(400) % 2 == 0)


def test_masked_and_improbable_entries_give_no_correspondence():
    """Log-probabilities far below float32's range (masked: -1e12) are clamped before the exp and still never
    pass the confidence threshold."""
    cfg = get_config("indoor-small").fine
    p, k = 2, 8
    g = torch.Generator().manual_seed(2)
    points = torch.randn(p, k, 3, generator=g)
    scores = torch.full((p, k + 1, k + 1) if cfg.use_dustbin else (p, k, k), -1e12)
    for i in range(k):
        scores[:, i, i] = 0.0  # certain matches on the diagonal
    scores[0, 0, 1] = -95.0  # a subnormal probability without the clamp
    masks = torch.ones(p, k, dtype=torch.bool)
    result = lgr.local_to_global_registration(points, points, masks, masks, scores, None, cfg)
    pairs = result.debug["corr_mat_nonzero"]
    assert len(pairs) == p * k and torch.equal(pairs[:, 1], pairs[:, 2])
    torch.testing.assert_close(result.transform, torch.eye(4), atol=1e-5, rtol=0)


def _reference_correspondence_matrix(score_mat, ref_masks, src_masks, k, threshold, mutual):
    """The reference's formulation: scatter the top-k values of every row / column, then threshold."""
    row_vals, row_idx = score_mat.topk(k=min(k, score_mat.shape[2]), dim=2)
    ref_sel = torch.zeros_like(score_mat).scatter_(2, row_idx, row_vals) > threshold
    col_vals, col_idx = score_mat.topk(k=min(k, score_mat.shape[1]), dim=1)
    src_sel = torch.zeros_like(score_mat).scatter_(1, col_idx, col_vals) > threshold
    corr = (ref_sel & src_sel) if mutual else (ref_sel | src_sel)
    return corr & (ref_masks.unsqueeze(2) & src_masks.unsqueeze(1))


def test_correspondence_matrix_is_the_reference_selection_ties_included():
    gen = torch.Generator().manual_seed(0)
    for trial in range(120):
        p, n, m = torch.randint(1, 30, (3,), generator=gen).tolist()
        probs = torch.softmax(torch.randn(p, n, m, generator=gen) * 6 * torch.rand(1, generator=gen), dim=2)
        if trial % 3 == 0:
            probs = (probs * 10).round() / 10  # many exact ties, some straddling the k-th place
        threshold, k = [0.0, 0.01, 0.05, 0.2][trial % 4], [1, 2, 3, 5][(trial // 4) % 4]
        ref_masks = torch.rand(p, n, generator=gen) > 0.2
        src_masks = torch.rand(p, m, generator=gen) > 0.2
        for mutual in (True, False):
            got = lgr.correspondence_matrix(probs, ref_masks, src_masks, k, threshold, mutual)
            want = _reference_correspondence_matrix(probs, ref_masks, src_masks, k, threshold, mutual)
            assert got.dtype == torch.bool and torch.equal(got, want), (trial, k, threshold, mutual)
