"""The inference path of the geometric structure embedding (tabulated projections, row chunks) against the
exact autograd path."""

import pytest
import torch

from hybridpoint.model import transformer as T


@pytest.mark.parametrize("reduction", ["max", "mean"])
@pytest.mark.parametrize("n", [5, 150])  # 5 nodes: too few for the table (exact path); 150: tabulated
def test_inference_embedding_equals_exact(reduction, n, monkeypatch):
    torch.manual_seed(0)
    emb = T.GeometricStructureEmbedding(64, sigma_d=0.2, sigma_a=15.0, angle_k=3, reduction_a=reduction)
    points = torch.rand(1, n, 3) * 3.0
    exact = emb(points).detach()  # grad mode: exact sin/cos products
    monkeypatch.setattr(T, "EMBED_CHUNK", 1000)  # several chunks, the last one partial
    with torch.no_grad():
        fast = emb(points)
    assert fast.shape == exact.shape == (1, n, n, 64)
    torch.testing.assert_close(fast, exact, rtol=0, atol=2e-5)


def test_table_is_used_only_when_it_pays():
    emb = T.GeometricStructureEmbedding(64, 0.2, 15.0, 3)
    with torch.no_grad():
        small = emb._projector(emb.proj_d, torch.rand(1, 5, 5))
        large = emb._projector(emb.proj_d, torch.rand(1, 150, 150))
        negative = emb._projector(emb.proj_d, -torch.rand(1, 150, 150))
    assert small.__name__ == "exact" and negative.__name__ == "exact"
    assert large.__name__ == "interpolated"
