"""The exponential-domain Sinkhorn (inference) against the log-domain iteration and against its own plain loop."""

from __future__ import annotations

import pytest
import torch

from hybridpoint.model.sinkhorn import LearnableLogOptimalTransport


def random_patches(seed: int, b: int = 40, n: int = 24, m: int = 20):
    g = torch.Generator().manual_seed(seed)
    scores = torch.randn(b, n, m, generator=g) * 3.0
    row_masks = torch.rand(b, n, generator=g) > 0.2
    col_masks = torch.rand(b, m, generator=g) > 0.2
    row_masks[:, 0] = col_masks[:, 0] = True
    row_masks[-1] = False  # a patch with no valid row
    return scores, row_masks, col_masks


@pytest.mark.parametrize("iterations", [100, 37, 3])
def test_fast_path_equals_log_domain(iterations):
    ot = LearnableLogOptimalTransport(iterations)
    scores, rows, cols = random_patches(0)
    with torch.no_grad():
        fast = ot(scores, rows, cols, fast=True)
        slow = ot(scores, rows, cols, fast=False)
    valid = slow > -1e9
    assert torch.equal(valid, fast > -1e9)
    assert torch.allclose(fast[valid], slow[valid], rtol=1e-4, atol=2e-4)


@pytest.mark.parametrize("iterations", [100, 40, 7])
def test_converged_patches_set_aside_change_nothing(iterations):
    """Setting converged patches aside gives exactly the scaling vectors of every round on every patch."""
    ot = LearnableLogOptimalTransport(iterations)
    scores, rows, cols = random_patches(1, b=60)
    kernel = torch.exp(scores - scores.amax((1, 2), keepdim=True)) * rows[:, :, None] * cols[:, None, :]
    kernel_t = kernel.transpose(1, 2).contiguous()
    mu = torch.rand(60, 24, generator=torch.Generator().manual_seed(2)) + 0.1
    nu = torch.rand(60, 20, generator=torch.Generator().manual_seed(3)) + 0.1
    a, b = ot._scale(kernel, kernel_t, mu, nu)
    tiny = torch.finfo(kernel.dtype).tiny
    a_ref, b_ref = torch.ones_like(mu), torch.ones_like(nu)
    for _ in range(iterations):
        a_ref = mu / torch.bmm(b_ref.unsqueeze(1), kernel_t).squeeze(1).clamp(min=tiny)
        b_ref = nu / torch.bmm(a_ref.unsqueeze(1), kernel).squeeze(1).clamp(min=tiny)
    torch.testing.assert_close(a, a_ref, rtol=1e-6, atol=0)
    torch.testing.assert_close(b, b_ref, rtol=1e-6, atol=0)
