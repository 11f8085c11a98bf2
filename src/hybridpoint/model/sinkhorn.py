"""Optimal transport with a learnable dustbin (SuperGlue-style), as GeoTransformer's
``LearnableLogOptimalTransport``.

Training uses the reference's log-domain iteration (autograd through 100 rounds of log-sum-exp). Inference
runs the algebraically identical iteration in the exponential domain (one ``exp``, then scaling vectors and
batched vector-matrix products), which gives the same iterates up to round-off and is several times
faster.
"""

from __future__ import annotations

import torch
import torch.nn as nn

_INF = 1e12
_CHECK_EVERY = 10  # rounds between the convergence checks of the exponential-domain iteration
_SETTLED = 1e-8  # bound on the remaining log-domain change of a patch's plan that counts as settled


def _log_spread(b: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
    """max - min over the positive entries of log(b / previous): (B, M), (B, M) -> (B,) (-inf when none)."""
    valid = (b > 0) & (previous > 0)
    ratio = torch.log(b) - torch.log(previous)
    return ratio.masked_fill(~valid, -torch.inf).amax(1) - ratio.masked_fill(~valid, torch.inf).amin(1)


def _kernel(finite: torch.Tensor, valid_rows: torch.Tensor, valid_cols: torch.Tensor) -> torch.Tensor:
    """``exp(shifted)`` of the (B, N, M) shifted scores, which are -inf outside the valid rows and columns
    (``valid_rows`` (B, N, 1), ``valid_cols`` (B, 1, M), 0 or 1), given ``finite = _finite(shifted)``.

    On CPUs torch's exp takes a slow path for inputs whose result underflows, -inf included: 10-40x a normal exp,
    and most of a patch's entries are masked. They get exp(0) instead and are then zeroed (two broadcast
    products, cheaper than a (B, N, M) mask): the same bits."""
    return torch.exp(finite).mul_(valid_rows).mul_(valid_cols)


def _finite(x: torch.Tensor) -> torch.Tensor:
    """x with -inf replaced by 0 (nan and +inf kept)."""
    return x.nan_to_num(nan=torch.nan, posinf=torch.inf, neginf=0.0)


def _marginal_terms(row_masks: torch.Tensor, col_masks: torch.Tensor,
                    dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B,) valid rows, valid columns and the normalisation ``-log(rows + cols)`` of (B, N) / (B, M) masks."""
    num_rows, num_cols = row_masks.to(dtype).sum(1), col_masks.to(dtype).sum(1)
    return num_rows, num_cols, -torch.log(num_rows + num_cols)


class LearnableLogOptimalTransport(nn.Module):
    def __init__(self, num_iterations: int = 100):
        super().__init__()
        self.num_iterations = num_iterations
        self.alpha = nn.Parameter(torch.tensor(1.0))

    def forward(self, scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor,
                fast: bool | None = None) -> torch.Tensor:
        """
        Args:
            scores: (B, N, M) patch score matrices.
            row_masks / col_masks: (B, N) / (B, M) bool, True for valid points.
            fast: exponential-domain iteration; default: when no gradient is needed.
        Returns:
            (B, N+1, M+1) log assignment with the dustbin row and column, ``+ log(N_valid + M_valid)`` as the
            reference returns it; masked entries are about -1e12.
        """
        if fast is None:
            fast = not (torch.is_grad_enabled() and (scores.requires_grad or self.alpha.requires_grad))
        if fast and (trimmed := self._trimmed(scores, row_masks, col_masks)) is not None:
            return trimmed
        return self._solve(scores, row_masks, col_masks, fast)

    def _solve(self, scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor,
               fast: bool) -> torch.Tensor:
        """:meth:`forward` on the matrices as given (all N rows and M columns)."""
        b, n, m = scores.shape
        pad_rows = torch.zeros(b, n + 1, dtype=torch.bool, device=scores.device)
        pad_cols = torch.zeros(b, m + 1, dtype=torch.bool, device=scores.device)
        pad_rows[:, :n] = ~row_masks
        pad_cols[:, :m] = ~col_masks
        pad_mask = pad_rows.unsqueeze(2) | pad_cols.unsqueeze(1)
        alpha = self.alpha.to(scores.dtype)
        padded = torch.cat([torch.cat([scores, alpha.expand(b, n, 1)], -1), alpha.expand(b, 1, m + 1)], 1)

        num_rows, num_cols, norm = _marginal_terms(row_masks, col_masks, scores.dtype)
        log_mu = torch.cat([norm[:, None].expand(b, n), (torch.log(num_cols) + norm)[:, None]], 1)
        log_nu = torch.cat([norm[:, None].expand(b, m), (torch.log(num_rows) + norm)[:, None]], 1)
        log_mu = log_mu.masked_fill(pad_rows, -_INF)
        log_nu = log_nu.masked_fill(pad_cols, -_INF)

        if fast:  # masks the scores itself (with -inf)
            out = self._exp_domain(padded, log_mu, log_nu, pad_rows, pad_cols, pad_mask)
        else:
            out = self._log_domain(padded.masked_fill(pad_mask, -_INF), log_mu, log_nu)
        return out - norm[:, None, None]

    def _trimmed(self, scores: torch.Tensor, row_masks: torch.Tensor,
                 col_masks: torch.Tensor) -> torch.Tensor | None:
        """The exponential-domain result computed on the leading ``R`` rows and ``C`` columns only, when every
        patch's valid points come first (as the k-nearest patches do) and the longest holds ``R`` < N rows or
        ``C`` < M columns; None otherwise. A masked row or column has a zero marginal and a zero kernel, so it
        adds exact zeros to every product: the iterates of the valid entries are those of the full matrices,
        for a fraction of the work (patches are ~40 % valid on 3DLoMatch pairs, the longest ~75 %)."""
        b, n, m = scores.shape
        num_rows, num_cols = row_masks.sum(1), col_masks.sum(1)  # (B,)
        r, c = int(num_rows.max()) if b else 0, int(num_cols.max()) if b else 0
        if (r == n and c == m) or r == 0 or c == 0:
            return None
        prefix_rows = torch.arange(n, device=scores.device) < num_rows[:, None]
        prefix_cols = torch.arange(m, device=scores.device) < num_cols[:, None]
        if not (torch.equal(prefix_rows, row_masks) and torch.equal(prefix_cols, col_masks)):
            return None
        inner = self._solve(scores[:, :r, :c], row_masks[:, :r], col_masks[:, :c], fast=True)  # (B, r+1, c+1)
        # The masked entries as the full computation leaves them: -1e12 less the normalisation.
        norm = _marginal_terms(row_masks, col_masks, scores.dtype)[2]  # (B,)
        out = scores.new_full((b, n + 1, m + 1), -_INF) - norm[:, None, None]  # (B, N+1, M+1)
        out[:, :r, :c] = inner[:, :r, :c]
        out[:, :r, m] = inner[:, :r, c]  # the dustbin column
        out[:, n, :c] = inner[:, r, :c]  # the dustbin row
        out[:, n, m] = inner[:, r, c]
        return out

    def _log_domain(self, scores, log_mu, log_nu):
        u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
        for _ in range(self.num_iterations):
            u = log_mu - torch.logsumexp(scores + v.unsqueeze(1), dim=2)
            v = log_nu - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
        return scores + u.unsqueeze(2) + v.unsqueeze(1)

    def _exp_domain(self, scores, log_mu, log_nu, pad_rows, pad_cols, pad_mask):
        # Shift every row by its max r_i, then every column by its max c_j: all entries of exp(S - r - c) are
        # <= 1 and every valid row and column holds a 1, so no row sum underflows whatever the score range.
        # The scaling vectors absorb the shifts; the output S + log a + log b is unchanged.
        masked = scores.masked_fill(pad_mask, -torch.inf)
        r = masked.amax(dim=2, keepdim=True)
        r = torch.where(torch.isfinite(r), r, torch.zeros_like(r))
        shifted = masked - r
        c = shifted.amax(dim=1, keepdim=True)
        c = torch.where(torch.isfinite(c), c, torch.zeros_like(c))
        shifted.sub_(c)
        # float32 while every valid entry stays a normal number (> e^-80), else float64. (The masked entries are
        # the only -inf; nan_to_num is several times faster than masked_fill.)
        finite = _finite(shifted)
        low = finite.amin()
        dtype = torch.float32 if float(low) > -80.0 else torch.float64
        shifted = shifted.to(dtype)
        kernel = _kernel(finite.to(dtype), (~pad_rows).to(dtype).unsqueeze(2),
                         (~pad_cols).to(dtype).unsqueeze(1))  # masked entries: 0
        kernel_t = kernel.transpose(1, 2).contiguous()
        mu, nu = torch.exp(log_mu.to(dtype)), torch.exp(log_nu.to(dtype))
        # Products of a tiny scaling and a tiny kernel entry underflow to subnormals, which are ~20x slower on x86
        # and contribute nothing (< 1e-308): flush them to zero while iterating.
        flushed = scores.device.type == "cpu" and torch.set_flush_denormal(True)
        try:
            a, b = self._scale(kernel, kernel_t, mu, nu)
        finally:
            if flushed:
                torch.set_flush_denormal(False)
        out = shifted.double() if dtype != torch.float64 else shifted
        out = out.add_(torch.log(a.double()).unsqueeze(2)).add_(torch.log(b.double()).unsqueeze(1))
        # Masked entries are -inf (or nan) here, as is anything that underflowed.
        return torch.nan_to_num_(out, nan=-_INF, posinf=-_INF, neginf=-_INF).to(scores.dtype)

    def _scale(self, kernel: torch.Tensor, kernel_t: torch.Tensor, mu: torch.Tensor,
               nu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The Sinkhorn scaling vectors after ``num_iterations`` rounds, up to a common factor per patch:
        (B, N, M), (B, M, N), (B, N), (B, M) -> (B, N), (B, M). Only ``a_i * b_j`` (the plan) is defined.

        Most patches settle long before the last round, and are then set aside every few rounds while the rest
        iterate on (the (B, N, M) kernels stream from memory on every round). A patch is settled when a round
        leaves ``b`` bitwise unchanged (every later round repeats it exactly), or, in float64, changes it only by a
        common factor up to a spread ``d`` of log-ratios with ``d * rounds_left <= _SETTLED``. The float64 case
        arises from marginals that balance only to float32 round-off: ``a`` and ``b`` then drift by reciprocal
        factors every round while the plan stays put. Sinkhorn contracts that spread (the Hilbert projective
        metric) from round to round, so the plan differs from the last round's by at most ``2 * _SETTLED`` in the
        log domain. Row-vector products (1, K) x (K, K) are several times faster than matrix-vector bmm.
        """
        tiny = torch.finfo(kernel.dtype).tiny
        a_out, b_out = torch.ones_like(mu), torch.ones_like(nu)
        active = torch.arange(len(mu), device=mu.device)
        a, b = a_out, b_out
        for step in range(1, self.num_iterations + 1):
            previous = b
            a = mu / torch.bmm(b.unsqueeze(1), kernel_t).squeeze(1).clamp(min=tiny)
            b = nu / torch.bmm(a.unsqueeze(1), kernel).squeeze(1).clamp(min=tiny)
            if step % _CHECK_EVERY == 0 and step < self.num_iterations:
                fixed = (b == previous).all(1)
                if b.dtype == torch.float64:  # float32 logs could not resolve the bound
                    fixed |= _log_spread(b, previous) * (self.num_iterations - step) <= _SETTLED
                if bool(fixed.any()):
                    done = active[fixed]
                    a_out[done], b_out[done] = a[fixed], b[fixed]
                    keep = ~fixed
                    if not bool(keep.any()):
                        return a_out, b_out
                    active, a, b, mu, nu = active[keep], a[keep], b[keep], mu[keep], nu[keep]
                    kernel, kernel_t = kernel[keep], kernel_t[keep]
        a_out[active], b_out[active] = a, b
        return a_out, b_out
