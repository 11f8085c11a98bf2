"""Geometric transformer: geometric structure embedding, self-attention with it, plain cross-attention.

Names follow GeoTransformer's modules (``embedding.proj_d``, ``layers.{i}.attention.attention.proj_q`` ...).
Batch-first tensors: (B, N, C). Self-attention score = (q·k + q·r) / sqrt(d_head) with r the projected
geometric embedding; the q·r term is computed as (W_pᵀq)·e so the (N, N, C) projection is never formed.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import TransformerConfig
from ..geometry import pairwise_sq_distance


class SinusoidalPositionalEmbedding(nn.Module):
    """Interleaved sin/cos embedding of a scalar: (...) -> (..., d_model)."""

    def __init__(self, d_model: int):
        super().__init__()
        if d_model % 2:
            raise ValueError(f"sinusoidal embedding needs an even width, got {d_model}")
        self.d_model = d_model
        div_indices = torch.arange(0, d_model, 2).float()
        self.register_buffer("div_term", torch.exp(div_indices * (-np.log(10000.0) / d_model)))

    def forward(self, indices: torch.Tensor) -> torch.Tensor:
        omegas = indices.reshape(-1, 1, 1) * self.div_term.reshape(1, -1, 1)
        emb = torch.cat([torch.sin(omegas), torch.cos(omegas)], dim=2)
        return emb.reshape(*indices.shape, self.d_model)


class GeometricStructureEmbedding(nn.Module):
    """Distance embedding plus the max (or mean) over the k nearest anchors' angle embeddings."""

    def __init__(self, hidden_dim: int, sigma_d: float, sigma_a: float, angle_k: int, reduction_a: str = "max"):
        super().__init__()
        self.sigma_d, self.angle_k, self.reduction_a = sigma_d, angle_k, reduction_a
        self.factor_a = 180.0 / (sigma_a * np.pi)
        self.embedding = SinusoidalPositionalEmbedding(hidden_dim)
        self.proj_d = nn.Linear(hidden_dim, hidden_dim)
        self.proj_a = nn.Linear(hidden_dim, hidden_dim)

    @torch.no_grad()
    def indices(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3) -> distance indices (B, N, N), angle indices (B, N, N, k)."""
        b, n, _ = points.shape
        dist = torch.sqrt(pairwise_sq_distance(points, points))
        k = min(self.angle_k, n - 1)
        knn = dist.topk(k=k + 1, dim=2, largest=False)[1][:, :, 1:]  # drop the point itself
        knn_points = torch.gather(points.unsqueeze(1).expand(b, n, n, 3), 2, knn.unsqueeze(3).expand(b, n, k, 3))
        ref_vec = (knn_points - points.unsqueeze(2)).unsqueeze(2)  # (B, N, 1, k, 3)
        anc_vec = (points.unsqueeze(1) - points.unsqueeze(2)).unsqueeze(3)  # (B, N, N, 1, 3)
        ref_vec, anc_vec = torch.broadcast_tensors(ref_vec, anc_vec)
        sin = torch.linalg.norm(torch.cross(ref_vec, anc_vec, dim=-1), dim=-1)
        cos = torch.sum(ref_vec * anc_vec, dim=-1)
        return dist / self.sigma_d, torch.atan2(sin, cos) * self.factor_a

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) -> (B, N, N, hidden)."""
        d_idx, a_idx = self.indices(points)
        project_d = self._projector(self.proj_d, d_idx)
        project_a = self._projector(self.proj_a, a_idx) if a_idx.shape[3] else None
        if torch.is_grad_enabled():
            return self._embed(project_d, project_a, d_idx, a_idx)
        # Inference: row chunks, so the (B, N, N, hidden) result is the only large buffer (memory and cache).
        out = d_idx.new_empty(*d_idx.shape, self.proj_d.out_features)
        d_flat, a_flat = d_idx.reshape(-1), a_idx.reshape(-1, a_idx.shape[3])
        out_flat = out.view(-1, out.shape[-1])
        for r in range(0, d_flat.shape[0], EMBED_CHUNK):
            self._embed(project_d, project_a, d_flat[r:r + EMBED_CHUNK], a_flat[r:r + EMBED_CHUNK],
                        out=out_flat[r:r + EMBED_CHUNK])
        return out

    def _embed(self, project_d: Callable, project_a: Callable | None, d_idx: torch.Tensor, a_idx: torch.Tensor,
               out: torch.Tensor | None = None) -> torch.Tensor:
        """Distance indices (...), angle indices (..., k) -> (..., hidden). With ``out`` (inference) the result is
        written there and every step runs in place; without it (autograd) nothing is modified in place."""
        inplace = out is not None
        emb = project_d(d_idx, out)
        emb = emb.add_(self.proj_d.bias) if inplace else emb + self.proj_d.bias
        if project_a is None:  # a single node has no angle anchor
            return emb
        if self.reduction_a == "max":
            # max_k (x_k + b) = max_k x_k + b exactly, so the bias is added once after the running max.
            a_emb = project_a(a_idx[..., 0])
            scratch = torch.empty_like(a_emb) if inplace else None
            for k in range(1, a_idx.shape[-1]):
                x = project_a(a_idx[..., k], scratch)
                a_emb = torch.maximum(a_emb, x, out=a_emb) if inplace else torch.maximum(a_emb, x)
            a_emb = a_emb.add_(self.proj_a.bias) if inplace else a_emb + self.proj_a.bias
        else:
            a_emb = (project_a(a_idx) + self.proj_a.bias).mean(dim=-2)
        return emb.add_(a_emb) if inplace else emb + a_emb

    def _projector(self, linear: nn.Linear, indices: torch.Tensor) -> Callable[..., torch.Tensor]:
        """A function ``x (...), out=None -> linear.weight @ embedding(x) (..., D)`` (no bias; written into
        ``out`` if given) for indices in the range of ``indices``. The embedding is ``[sin ω0 x, cos ω0 x, sin ω1
        x, ...]``, so the product splits into a sine and a cosine part, without building the interleaved tensor.

        At inference, when there are many more indices than table rows, the projection (a smooth function of
        the scalar index, frequencies ω ≤ 1) is tabulated every ``LUT_STEP`` and interpolated linearly: error
        ≤ LUT_STEP² / 8 · max|f''| ≈ 1e-6, for a fraction of the matrix products."""
        div_term = self.embedding.div_term

        def exact(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
            result = _exact_projection(linear, x.reshape(-1), div_term).reshape(*x.shape, -1)
            return result if out is None else out.copy_(result)

        if torch.is_grad_enabled() or indices.numel() == 0:
            return exact
        lo, hi = float(indices.min()), float(indices.max())
        rows = int(math.ceil(hi / LUT_STEP)) + 2
        per_call = indices[..., 0].numel() if indices.dim() == 4 else indices.numel()  # one anchor at a time
        if lo < 0 or not math.isfinite(hi) or rows * 2 > per_call:
            return exact
        table = _exact_projection(linear, torch.arange(rows, device=indices.device, dtype=indices.dtype) * LUT_STEP,
                                  div_term)

        def interpolated(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
            pos = x.reshape(-1) * (1.0 / LUT_STEP)
            i0 = pos.floor()
            t = (pos - i0).unsqueeze(1)
            i0 = i0.long()
            low = torch.index_select(table, 0, i0, out=out.view(-1, table.shape[1]) if out is not None else None)
            return low.lerp_(table.index_select(0, i0 + 1), t).view(*x.shape, -1)

        return interpolated


LUT_STEP = 1.0 / 512  # a power of two: grid points are exact in float32
EMBED_CHUNK = 2048  # rows of the inference embedding computed at a time


def _exact_projection(linear: nn.Linear, flat: torch.Tensor, div_term: torch.Tensor) -> torch.Tensor:
    """(n,) indices -> (n, D) ``linear.weight @ embedding(x)`` (no bias)."""
    omegas = flat.reshape(-1, 1) * div_term  # (n, D/2)
    out = torch.sin(omegas) @ linear.weight[:, 0::2].T
    return out.addmm_(torch.cos(omegas), linear.weight[:, 1::2].T)


def _heads(x: torch.Tensor, h: int) -> torch.Tensor:
    b, n, c = x.shape
    return x.reshape(b, n, h, c // h).transpose(1, 2)  # (B, H, N, c)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    b, h, n, c = x.shape
    return x.transpose(1, 2).reshape(b, n, h * c)


class MultiHeadAttention(nn.Module):
    """Plain multi-head attention (cross layers)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)

    def forward(self, q_in, kv_in, key_masks=None, embed=None):
        h = self.num_heads
        q, k, v = _heads(self.proj_q(q_in), h), _heads(self.proj_k(kv_in), h), _heads(self.proj_v(kv_in), h)
        scores = torch.matmul(q, k.transpose(-1, -2))
        if embed is not None:
            scores = scores + self._position_scores(q, embed)
        scores = scores / math.sqrt(q.shape[-1])
        if key_masks is not None:
            scores = scores.masked_fill(~key_masks[:, None, None, :], float("-inf"))
        return _merge_heads(torch.matmul(F.softmax(scores, dim=-1), v))

    def _position_scores(self, q: torch.Tensor, embed: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class RPEMultiHeadAttention(MultiHeadAttention):
    """Attention with the geometric embedding as relative position: adds q·(W_p e + b_p)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__(d_model, num_heads)
        self.proj_p = nn.Linear(d_model, d_model)

    def _position_scores(self, q: torch.Tensor, embed: torch.Tensor) -> torch.Tensor:
        b, h, n, c = q.shape
        w = self.proj_p.weight.reshape(h, c, -1)  # (H, c, D)
        q_w = torch.einsum("bhnc,hcd->bhnd", q, w)  # (B, H, N, D)
        bias = torch.einsum("bhnc,hc->bhn", q, self.proj_p.bias.reshape(h, c)).unsqueeze(-1)
        return torch.einsum("bhnd,bnmd->bhnm", q_w, embed) + bias


class AttentionLayer(nn.Module):
    """Attention -> linear -> residual + LayerNorm."""

    def __init__(self, d_model: int, num_heads: int, rpe: bool):
        super().__init__()
        self.attention = (RPEMultiHeadAttention if rpe else MultiHeadAttention)(d_model, num_heads)
        self.linear = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x, memory, key_masks=None, embed=None):
        return self.norm(self.linear(self.attention(x, memory, key_masks, embed)) + x)


class AttentionOutput(nn.Module):
    """FFN d -> 2d -> d with ReLU, residual + LayerNorm."""

    def __init__(self, d_model: int):
        super().__init__()
        self.expand = nn.Linear(d_model, 2 * d_model)
        self.squeeze = nn.Linear(2 * d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x):
        return self.norm(x + self.squeeze(F.relu(self.expand(x))))


class TransformerLayer(nn.Module):
    def __init__(self, d_model: int, num_heads: int, rpe: bool):
        super().__init__()
        self.attention = AttentionLayer(d_model, num_heads, rpe)
        self.output = AttentionOutput(d_model)

    def forward(self, x, memory, key_masks=None, embed=None):
        return self.output(self.attention(x, memory, key_masks, embed))


class ConditionalTransformer(nn.Module):
    """self / cross blocks; cross is sequential (ref first, then src attends to the updated ref)."""

    def __init__(self, blocks: list[str], d_model: int, num_heads: int):
        super().__init__()
        for block in blocks:
            if block not in ("self", "cross"):
                raise ValueError(f"unknown transformer block '{block}' (use 'self' or 'cross')")
        self.blocks = list(blocks)
        self.layers = nn.ModuleList([TransformerLayer(d_model, num_heads, b == "self") for b in blocks])

    def forward(self, ref, src, ref_embed, src_embed, ref_masks=None, src_masks=None, trace=None):
        for i, (block, layer) in enumerate(zip(self.blocks, self.layers)):
            if block == "self":
                ref = layer(ref, ref, ref_masks, ref_embed)
                src = layer(src, src, src_masks, src_embed)
            else:
                ref = layer(ref, src, src_masks)
                src = layer(src, ref, ref_masks)
            if trace is not None:
                trace.append((ref, src))
        return ref, src


class GeometricTransformer(nn.Module):
    """in_proj -> conditional transformer with geometric embedding -> out_proj."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.embedding = GeometricStructureEmbedding(cfg.hidden_dim, cfg.sigma_d, cfg.sigma_a, cfg.angle_k,
                                                     cfg.reduction_a)
        self.in_proj = nn.Linear(cfg.input_dim, cfg.hidden_dim)
        self.transformer = ConditionalTransformer(cfg.blocks, cfg.hidden_dim, cfg.num_heads)
        self.out_proj = nn.Linear(cfg.hidden_dim, cfg.output_dim)

    def embed(self, ref_points: torch.Tensor, src_points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each cloud's geometric structure embedding: (B, N, 3), (B, M, 3) -> (B, N, N, D), (B, M, M, D).
        Distances and angles within a cloud: a rigid move of the cloud leaves them unchanged."""
        return self.embedding(ref_points), self.embedding(src_points)

    def forward(self, ref_points: torch.Tensor, src_points: torch.Tensor, ref_feats: torch.Tensor,
                src_feats: torch.Tensor, ref_masks=None, src_masks=None, trace: list | None = None,
                embeddings: tuple[torch.Tensor, torch.Tensor] | None = None):
        """
        Args:
            ref_points / src_points: (B, N, 3) / (B, M, 3) node coordinates.
            ref_feats / src_feats: (B, N, input_dim) / (B, M, input_dim).
            trace: optional list that receives the embeddings, in-projections and every layer's outputs.
            embeddings: :meth:`embed` of these points (or of a rigid move of them), if already computed.
        Returns:
            (B, N, output_dim), (B, M, output_dim) — not normalised.
        """
        ref_embed, src_embed = embeddings if embeddings is not None else self.embed(ref_points, src_points)
        ref, src = self.in_proj(ref_feats), self.in_proj(src_feats)
        if trace is not None:
            trace.extend([(ref_embed, src_embed), (ref, src)])
        ref, src = self.transformer(ref, src, ref_embed, src_embed, ref_masks, src_masks, trace)
        return self.out_proj(ref), self.out_proj(src)
