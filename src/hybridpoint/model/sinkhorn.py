"""Optimal transport with a learnable dustbin (SuperGlue-style), as GeoTransformer's
``LearnableLogOptimalTransport``.

Training uses the reference's log-domain iteration (autograd through 100 rounds of log-sum-exp). Inference
runs the algebraically identical iteration in the exponential domain (one ``exp``, then scaling vectors and
batched mat-vec products, in float64), which gives the same iterates up to round-off and is several times
faster.
"""

from __future__ import annotations

import torch
import torch.nn as nn

_INF = 1e12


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
        b, n, m = scores.shape
        pad_rows = torch.zeros(b, n + 1, dtype=torch.bool, device=scores.device)
        pad_cols = torch.zeros(b, m + 1, dtype=torch.bool, device=scores.device)
        pad_rows[:, :n] = ~row_masks
        pad_cols[:, :m] = ~col_masks
        pad_mask = pad_rows.unsqueeze(2) | pad_cols.unsqueeze(1)
        alpha = self.alpha.to(scores.dtype)
        padded = torch.cat([torch.cat([scores, alpha.expand(b, n, 1)], -1), alpha.expand(b, 1, m + 1)], 1)
        padded = padded.masked_fill(pad_mask, -_INF)

        num_rows = row_masks.to(scores.dtype).sum(1)
        num_cols = col_masks.to(scores.dtype).sum(1)
        norm = -torch.log(num_rows + num_cols)  # (B,)
        log_mu = torch.cat([norm[:, None].expand(b, n), (torch.log(num_cols) + norm)[:, None]], 1)
        log_nu = torch.cat([norm[:, None].expand(b, m), (torch.log(num_rows) + norm)[:, None]], 1)
        log_mu = log_mu.masked_fill(pad_rows, -_INF)
        log_nu = log_nu.masked_fill(pad_cols, -_INF)

        if fast is None:
            fast = not (torch.is_grad_enabled() and (scores.requires_grad or self.alpha.requires_grad))
        if fast:
            out = self._exp_domain(padded, log_mu, log_nu, pad_mask)
        else:
            out = self._log_domain(padded, log_mu, log_nu)
        return out - norm[:, None, None]

    def _log_domain(self, scores, log_mu, log_nu):
        u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
        for _ in range(self.num_iterations):
            u = log_mu - torch.logsumexp(scores + v.unsqueeze(1), dim=2)
            v = log_nu - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
        return scores + u.unsqueeze(2) + v.unsqueeze(1)

    def _exp_domain(self, scores, log_mu, log_nu, pad_mask):
        s64 = scores.double()
        shift = s64.masked_fill(pad_mask, -torch.inf).amax(dim=(1, 2), keepdim=True)
        shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
        kernel = torch.exp(s64 - shift).masked_fill(pad_mask, 0.0)  # (B, N+1, M+1)
        mu, nu = torch.exp(log_mu.double()), torch.exp(log_nu.double())
        kernel_t = kernel.transpose(1, 2).contiguous()
        a = torch.ones_like(mu)
        bvec = torch.ones_like(nu)
        for _ in range(self.num_iterations):
            a = mu / torch.bmm(kernel, bvec.unsqueeze(2)).squeeze(2).clamp(min=1e-300)
            bvec = nu / torch.bmm(kernel_t, a.unsqueeze(2)).squeeze(2).clamp(min=1e-300)
        with torch.no_grad():
            out = (s64 - shift) + torch.log(a).unsqueeze(2) + torch.log(bvec).unsqueeze(1)
        out = out.masked_fill(pad_mask | ~torch.isfinite(out), -_INF)
        return out.to(scores.dtype)
