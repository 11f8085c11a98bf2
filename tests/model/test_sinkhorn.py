"""The exponential-domain Sinkhorn (inference) against the log-domain iteration and against its own plain loop."""

from __future__ import annotations

import pytest
import torch

from hybridpoint.model.sinkhorn import LearnableLogOptimalTransport, _finite, _kernel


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


def plain_iteration(kernel, kernel_t, mu, nu, iterations):
    tiny = torch.finfo(kernel.dtype).tiny
    a, b = torch.ones_like(mu), torch.ones_like(nu)
    for _ in range(iterations):
        a = mu / torch.bmm(b.unsqueeze(1), kernel_t).squeeze(1).clamp(min=tiny)
        b = nu / torch.bmm(a.unsqueeze(1), kernel).squeeze(1).clamp(min=tiny)
    return a, b


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("iterations", [100, 40, 7])
def test_settled_patches_set_aside_change_nothing(iterations, dtype):
    """Setting settled patches aside gives the plan (log a_i + log b_j) of every round on every patch, also in
    float64 with marginals that balance only to float32 round-off (a and b then drift by reciprocal factors)."""
    ot = LearnableLogOptimalTransport(iterations)
    scores, rows, cols = random_patches(1, b=60)
    kernel = (torch.exp(scores - scores.amax((1, 2), keepdim=True)) * rows[:, :, None] * cols[:, None, :]).to(dtype)
    kernel_t = kernel.transpose(1, 2).contiguous()
    g = torch.Generator().manual_seed(2)
    mu = (torch.rand(60, 24, generator=g) + 0.1) * rows
    nu = (torch.rand(60, 20, generator=g) + 0.1) * cols
    mu, nu = mu / mu.sum(1, keepdim=True), nu / nu.sum(1, keepdim=True)  # balanced in float32 only
    mu, nu = mu.to(dtype), nu.to(dtype)
    a, b = ot._scale(kernel, kernel_t, mu, nu)
    a_ref, b_ref = plain_iteration(kernel, kernel_t, mu, nu, iterations)
    valid = rows[:, :, None] & cols[:, None, :]
    plan = (torch.log(a)[:, :, None] + torch.log(b)[:, None, :])[valid]
    plan_ref = (torch.log(a_ref)[:, :, None] + torch.log(b_ref)[:, None, :])[valid]
    torch.testing.assert_close(plan, plan_ref, rtol=0, atol=1e-6 if dtype == torch.float32 else 1e-7)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kernel_is_exp_bit_for_bit(dtype):
    """The kernel skips exp's slow path on the masked (-inf) entries and gives exp's bits everywhere, underflow
    (subnormals, 0) and nan included."""
    g = torch.Generator().manual_seed(4)
    special = torch.tensor([-1e12, -800.0, -745.0, -708.0, -103.0, -87.5, -87.0, 0.0, float("nan")])
    x = (-torch.rand(3, 40, 30, generator=g) * 800.0).to(dtype)
    x[0, 0, :9] = special.to(dtype)
    pad_rows, pad_cols = torch.rand(3, 40, generator=g) < 0.4, torch.rand(3, 30, generator=g) < 0.4
    pad_rows[0, 0], pad_cols[0, :9] = False, False
    masked = pad_rows.unsqueeze(2) | pad_cols.unsqueeze(1)
    x = x.masked_fill(masked, -float("inf"))
    kernel = _kernel(_finite(x), (~pad_rows).to(dtype).unsqueeze(2), (~pad_cols).to(dtype).unsqueeze(1))
    plain = torch.exp(x)
    assert torch.equal(kernel.isnan(), plain.isnan()) and bool(kernel.isnan().any())
    assert torch.equal(kernel.nan_to_num(), plain.nan_to_num())


def prefix_patches(seed: int, b: int = 30, n: int = 24, m: int = 20):
    """Patches whose valid points come first, as the k-nearest patches are; the longest shorter than n and m."""
    g = torch.Generator().manual_seed(seed)
    scores = torch.randn(b, n, m, generator=g) * 3.0
    rows = torch.arange(n) < torch.randint(1, n - 3, (b, 1), generator=g)
    cols = torch.arange(m) < torch.randint(1, m - 2, (b, 1), generator=g)
    return scores, rows, cols


@pytest.mark.parametrize("iterations", [100, 9])
def test_trimmed_patches_give_the_full_result(iterations, monkeypatch):
    """On patches whose valid points lead, the fast path iterates on the leading rows and columns only; the result
    (dustbins included) is the full-size one up to float32 round-off and the masked entries are the same bits."""
    ot = LearnableLogOptimalTransport(iterations)
    scores, rows, cols = prefix_patches(3)
    with torch.no_grad():
        assert ot._trimmed(scores, rows, cols) is not None
        trimmed = ot(scores, rows, cols, fast=True)
        slow = ot(scores, rows, cols, fast=False)
        monkeypatch.setattr(LearnableLogOptimalTransport, "_trimmed", lambda self, *args: None)
        full = ot(scores, rows, cols, fast=True)
    assert trimmed.shape == full.shape == (30, 25, 21)
    valid = full > -1e9
    assert torch.equal(valid, trimmed > -1e9) and torch.equal(trimmed[~valid], full[~valid])
    torch.testing.assert_close(trimmed[valid], full[valid], rtol=0, atol=1e-5)
    assert torch.allclose(trimmed[valid], slow[valid], rtol=1e-4, atol=2e-4)


def test_scattered_masks_are_not_trimmed():
    scores, rows, cols = random_patches(5)
    assert LearnableLogOptimalTransport(10)._trimmed(scores, rows, cols) is None
