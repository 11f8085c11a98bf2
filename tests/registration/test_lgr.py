"""LGR's inlier counting in cache-sized blocks, and its exp of the log assignment."""

from __future__ import annotations

import torch

from hybridpoint.config import get_config
from hybridpoint.registration import lgr


def _transforms(h: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(h, 3, 3, generator=g))
    T = torch.eye(4).repeat(h, 1, 1)
    T[:, :3, :3] = q * torch.sign(torch.det(q)).view(-1, 1, 1)
    T[:, :3, 3] = torch.randn(h, 3, generator=g) * 0.05
    return T


def test_inlier_counts_in_blocks_are_those_of_all_hypotheses_at_once(monkeypatch):
    g = torch.Generator().manual_seed(1)
    src = torch.randn(700, 3, generator=g)
    ref = src + torch.randn(700, 3, generator=g) * 0.05
    T = _transforms(37)
    at_once = (torch.linalg.norm(ref - lgr.apply_transform(src.unsqueeze(0), T), dim=2) < 0.1).sum(1)
    monkeypatch.setattr(lgr, "_CACHE_FLOATS", 3 * 700 * 5)  # blocks of 5 hypotheses (and a last one of 2)
    assert torch.equal(lgr._inlier_counts(ref, src, T, 0.1), at_once)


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
