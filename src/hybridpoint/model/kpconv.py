"""KPConv and the blocks of the KPConv-FPN backbone (Thomas et al. 2019, as used by GeoTransformer).

Module and parameter names follow the reference so that official checkpoints load strictly.
All points are stacked clouds (ref and src of every pair concatenated); neighbour matrices hold global row
indices padded with the number of support rows.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn

from .ops import gather_rows

_PAD_COORD = 1e6  # padded neighbours sit far away and get zero influence
_CHUNK = 2048  # query rows per step: bounds the (rows, H, K) influence tensor
_CACHE_FLOATS = 1 << 19  # a block of this many floats (2 MB) stays in a core's L2 cache


def kernel_point_disposition(kernel_size: int = 15, num_candidates: int = 100, seed: int | None = None,
                             max_steps: int = 10000) -> np.ndarray:
    """KPConv's repulsive kernel-point optimisation (``fixed='center'``) on the unit sphere.

    Points repel each other with a 1/d² force and are pulled to the centre with a linear force; the first point is
    fixed at the centre. Of ``num_candidates`` random starts the one with the smallest final gradient is kept, then
    the mean radius of the non-central points is scaled to 0.66, as in KPConv.

    Returns:
        (kernel_size, 3) float64 kernel points for radius 1.
    """
    rng = np.random.default_rng(seed)
    n = num_candidates * kernel_size
    pts = np.empty((0, 3))
    while len(pts) < n:  # rejection sampling in the shell 0.9 < |p| < 1, as KPConv
        cand = rng.random((2 * n, 3)) * 2.0 - 1.0
        d2 = np.sum(cand**2, axis=1)
        pts = np.vstack([pts, cand[(d2 < 1.0) & (d2 > 0.81)]])
    kp = pts[:n].reshape(num_candidates, kernel_size, 3)
    kp[:, 0, :] = 0.0
    moving_factor, decay, clip, thresh = 1e-2, 0.9995, 0.05, 1e-5
    old_norms = np.zeros((num_candidates, kernel_size))
    norms = old_norms
    for _ in range(max_steps):
        diff = kp[:, :, None, :] - kp[:, None, :, :]  # p_i - p_j
        d2 = np.sum(diff**2, axis=-1, keepdims=True)
        # Gradient of the energy sum_{i<j} 1/|p_i - p_j| + 5 |p_i|² for each point: moving against it pushes the
        # points apart (KPConv sums its (p_j - p_i) / d³ terms over axis 1, the same thing).
        grads = -np.sum(diff / (d2**1.5 + 1e-6), axis=2) + 10.0 * kp
        norms = np.linalg.norm(grads, axis=-1)
        if np.max(np.abs(old_norms[:, 1:] - norms[:, 1:])) < thresh:
            break
        old_norms = norms
        step = np.minimum(moving_factor * norms, clip)
        step[:, 0] = 0.0
        kp = kp - step[..., None] * grads / (norms[..., None] + 1e-6)
        moving_factor *= decay
    best = int(np.argmin(np.max(norms[:, 1:], axis=1)))
    kp = kp[best]
    kp *= 0.66 / np.mean(np.linalg.norm(kp[1:], axis=1))
    return kp


def random_kernel_points(kernel_size: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """A KPConv kernel disposition at ``radius``: random 3D rotation plus N(0, 0.01) jitter, as at KPConv init.

    Returns:
        (kernel_size, 3) float32.
    """
    base = _base_disposition(kernel_size)
    theta, phi, alpha = rng.random() * 2 * np.pi, (rng.random() - 0.5) * np.pi, rng.random() * 2 * np.pi
    axis = np.array([np.cos(theta) * np.cos(phi), np.sin(theta) * np.cos(phi), np.sin(phi)])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(alpha) * k + (1 - np.cos(alpha)) * (k @ k)
    points = (base + rng.normal(scale=0.01, size=base.shape)) * radius
    return (points @ rot).astype(np.float32)


def _disposition(kernel_size: int) -> np.ndarray:
    return kernel_point_disposition(kernel_size, num_candidates=20, seed=0, max_steps=3000)


# The base dispositions, computed once (as KPConv caches them in files): ``_disposition(15)``, which a test checks,
# spares every model construction (checkpoint loading included) 0.7 s of optimisation.
_DISPOSITIONS: dict[int, np.ndarray] = {15: np.array([
    [0, 0, 0],
    [-0.019419353059210279, 0.38443829182246408, -0.52864728816253848],
    [0.35998643975820899, -0.5527117834060713, -0.043052634309015611],
    [0.59332539170367116, -0.11162834722074018, 0.26914336246072196],
    [-0.3421205263524803, 0.19902639789921006, 0.52941110687363446],
    [0.46319061239762011, 0.46913540007441462, -0.047963680382260718],
    [0.531185985100328, -0.00255786736841466, -0.39340723665251165],
    [-0.07691651885097199, 0.6484994057216672, 0.10230556118546572],
    [-0.22441293949186816, -0.61790201344547135, -0.069067225660843931],
    [0.019419353225453646, -0.38443829074057045, 0.52864728892940571],
    [0.059050287410494666, -0.29480773360350532, -0.58867267786541866],
    [-0.54904830439324415, 0.35617208898650682, -0.092853377832095185],
    [-0.48105652619917511, -0.11545001395464843, -0.4383947929833148],
    [-0.57545915990189211, -0.24206332536741854, 0.21722375484098122],
    [0.24227525873744196, 0.26428779130507457, 0.5553278398160354],
])}


def _base_disposition(kernel_size: int) -> np.ndarray:
    if kernel_size not in _DISPOSITIONS:
        _DISPOSITIONS[kernel_size] = _disposition(kernel_size)
    return _DISPOSITIONS[kernel_size]


def _local_eigh(rel: torch.Tensor, valid: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenvalues (m, 3), ascending, and eigenvectors (m, 3, 3) (columns) of the covariance of each query's
    neighbour offsets ``rel`` (m, H, 3), weighted by ``radius - |offset|`` over the ``valid`` (m, H) neighbours."""
    w = (radius - rel.norm(dim=-1)).clamp_(min=0.0) * valid  # (m, H)
    cov = torch.einsum("mh,mhi,mhj->mij", w, rel, rel)  # (m, 3, 3)
    eye = torch.eye(3, dtype=rel.dtype, device=rel.device)
    return torch.linalg.eigh(cov + 1e-12 * eye)


def local_normals(rel: torch.Tensor, valid: torch.Tensor, radius: float, towards: torch.Tensor) -> torch.Tensor:
    """(m, 3) unit normals of each query's neighbourhood (:func:`_local_eigh`): the smallest eigenvector, signed
    to point along ``towards`` (m, 3) (the direction to the query's cloud centre: the inside of a room, the outside
    of an object). A rotation of the cloud turns them with it."""
    normal = _local_eigh(rel, valid, radius)[1][..., 0]  # (m, 3), smallest eigenvalue first
    side = (normal * towards).sum(-1, keepdim=True)  # (m, 1)
    return normal * torch.where(side < 0, -1.0, 1.0).to(rel.dtype)


def local_shape(rel: torch.Tensor, valid: torch.Tensor, radius: float) -> torch.Tensor:
    """(m, 3) linearity, planarity and scattering of each query's neighbourhood (:func:`_local_eigh`'s eigenvalues
    l0 <= l1 <= l2: ``(l2 - l1, l1 - l0, l0) / l2``, each in [0, 1], summing to 1; all 0 for a query without
    neighbours). They do not change when the cloud turns."""
    evals = _local_eigh(rel, valid, radius)[0].clamp(min=0.0)  # (m, 3)
    l0, l1, l2 = evals.unbind(-1)
    shape = torch.stack([l2 - l1, l1 - l0, l0], -1)  # (m, 3)
    return torch.where(l2.unsqueeze(-1) > 1e-9, shape / l2.clamp(min=1e-9).unsqueeze(-1), 0.0)


def _per_chunk(fn, q_points: torch.Tensor, s_points: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """``fn(rows, rel, valid)`` over chunks of ``_CHUNK`` queries, concatenated: ``rows`` the chunk's query slice,
    ``rel`` (m, H, 3) its neighbour offsets from the (M, 3) queries among the supports (``neighbor_indices``
    (M, H), padded with N), ``valid`` (m, H) which are real neighbours."""
    out = []
    with torch.no_grad():
        for start in range(0, len(q_points), _CHUNK):
            rows = slice(start, start + _CHUNK)
            idx = neighbor_indices[rows]  # (m, H)
            rel = s_points[idx.clamp(max=len(s_points) - 1)] - q_points[rows].unsqueeze(1)  # (m, H, 3)
            out.append(fn(rows, rel, idx < len(s_points)))
    return torch.cat(out, 0) if len(out) != 1 else out[0]


def point_shapes(points: torch.Tensor, neighbor_indices: torch.Tensor, radius: float) -> torch.Tensor:
    """(N, 3) :func:`local_shape` of every point over its (N, H) neighbours (padded with N)."""
    return _per_chunk(lambda rows, rel, valid: local_shape(rel, valid, radius), points, points, neighbor_indices)


def query_normals(q_points: torch.Tensor, s_points: torch.Tensor, neighbor_indices: torch.Tensor,
                  centres: torch.Tensor, radius: float) -> torch.Tensor:
    """(M, 3) :func:`local_normals` of the (M, 3) queries over their supports (``neighbor_indices`` (M, H), padded
    with N), each signed towards its cloud's centre in ``centres`` (M, 3)."""
    return _per_chunk(lambda rows, rel, valid: local_normals(rel, valid, radius, centres[rows] - q_points[rows]),
                      q_points, s_points, neighbor_indices)


class KPConv(nn.Module):
    """Rigid kernel point convolution with linear influence ``max(0, 1 - d / sigma)``.

    The output is divided by the number of neighbours whose input features sum to > 0 (at least 1): the
    reference's normalisation, which also excludes padded neighbours. With ``local_frames`` (not in the paper)
    the kernel sees each offset as (its distance from the normal line, 0, its height along the normal), given the
    query's oriented normal (:func:`query_normals`): the response then depends neither on the cloud's orientation
    nor on a direction within the surface, which no local frame fixes repeatably on flat ground.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 bias: bool = True, local_frames: bool = False):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.radius, self.sigma = kernel_size, radius, sigma
        self.local_frames = local_frames
        self.weights = nn.Parameter(torch.zeros(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", torch.zeros(kernel_size, 3))
        self.reset_parameters()

    def reset_parameters(self, rng: np.random.Generator | None = None) -> None:
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.in_channels * self.kernel_size
            bound = 1 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)
        rng = rng if rng is not None else np.random.default_rng()
        self.kernel_points.copy_(torch.from_numpy(random_kernel_points(self.kernel_size, self.radius, rng)))

    def _distance_kernel(self) -> torch.Tensor:
        """(7, K) matrix such that ``[x, y, z, x², y², z², 1] @ it`` is |p - k|² / sigma² for each kernel
        point k."""
        kernel, inv = self.kernel_points, 1.0 / self.sigma**2
        return torch.cat([kernel.T * (-2.0 * inv), kernel.new_full((3, len(kernel)), inv),
                          kernel.pow(2).sum(-1, keepdim=True).T * inv], 0)

    @staticmethod
    def _influence(neighbors: torch.Tensor, queries: torch.Tensor, kernel: torch.Tensor,
                   normals: torch.Tensor | None = None) -> torch.Tensor:
        """Linear influence ``max(0, 1 - |p - q - k| / sigma)``: (m, H, 3), (m, 3), (7, K) -> (m, H, K).

        |x - k|² = |x|² - 2x·k + |k|² as one GEMM, then clamping to [0, 1] before the root gives the ``max(0, .)``.
        Float32 round-off of the expansion (~5e-10 m²) only matters for a neighbour within ~1e-4 m of a kernel point
        other than the centre (the centre and the query itself are exact), which changes one weight by < 5e-4.
        Nothing here needs a gradient (kernel points and coordinates are fixed), so it all runs in place.
        """
        m, h, _ = neighbors.shape
        terms = neighbors.new_empty((m, h, 7))  # [x, x², 1] per neighbour, x relative to its query
        rel = torch.sub(neighbors, queries.unsqueeze(1), out=terms[..., :3])
        if normals is not None:  # (m, 3): offsets as (distance from the normal line, 0, height along it)
            height = torch.einsum("mhi,mi->mh", rel, normals)
            radial = (rel.square().sum(-1) - height.square()).clamp_(min=0.0).sqrt_()
            terms[..., 0], terms[..., 1], terms[..., 2] = radial, 0.0, height
        torch.square(rel, out=terms[..., 3:6])
        terms[..., 6] = 1.0
        influence = (terms.view(m * h, 7) @ kernel).view(m, h, -1)  # (m * H, 7) @ (7, K) -> (m, H, K) = |x - k|²/σ²
        return influence.clamp_(0.0, 1.0).sqrt_().neg_().add_(1.0)

    def forward(self, s_feats: torch.Tensor, q_points: torch.Tensor, s_points: torch.Tensor,
                neighbor_indices: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        """
        Args:
            s_feats: (N, C_in) support features.
            q_points: (M, 3) query points.
            s_points: (N, 3) support points.
            neighbor_indices: (M, H) int64 indices into supports, padded with N.
            normals: (M, 3) the queries' :func:`query_normals` (``local_frames`` only).
        Returns:
            (M, C_out) features.
        """
        if self.local_frames and normals is None:
            raise ValueError("a KPConv with local frames needs the normals of its queries")
        pad = s_points.new_full((1, 3), _PAD_COORD)
        padded_points = torch.cat([s_points, pad], 0)  # (N+1, 3), row N far away
        padded_feats = torch.cat([s_feats, s_feats.new_zeros((1, s_feats.shape[1]))], 0)  # (N+1, C_in)
        # The reference divides by the neighbours whose features sum to > 0; summing before the gather gives the
        # same bits for a fraction of the work.
        feat_positive = (padded_feats.sum(-1) > 0).to(s_feats.dtype)  # (N+1,)
        weights = self.weights.reshape(-1, self.out_channels)  # (K * C_in, C_out)
        kernel = self._distance_kernel()
        outputs = []
        for start in range(0, neighbor_indices.shape[0], _CHUNK):
            idx = neighbor_indices[start:start + _CHUNK]  # (m, H)
            m, h = idx.shape
            flat = idx.reshape(-1)
            neighbors = torch.index_select(padded_points, 0, flat).view(m, h, 3)
            queries = q_points[start:start + _CHUNK]
            chunk_normals = normals[start:start + _CHUNK] if self.local_frames else None
            influence = self._influence(neighbors, queries, kernel, chunk_normals)  # (m, H, K)
            neighbor_feats = torch.index_select(padded_feats, 0, flat).view(m, h, -1)  # (m, H, C_in)
            weighted = torch.bmm(influence.transpose(1, 2), neighbor_feats)  # (m, K, C_in), BLAS reads it transposed
            neighbor_num = torch.index_select(feat_positive, 0, flat).view(m, h).sum(-1).clamp_(min=1)  # (m,)
            outputs.append((weighted.reshape(m, -1) @ weights) / neighbor_num.unsqueeze(1))  # (m, C_out)
        out = torch.cat(outputs, 0) if len(outputs) != 1 else outputs[0]
        if self.bias is not None:
            out = out + self.bias
        return out


def _leaky_relu(x: torch.Tensor) -> torch.Tensor:
    """LeakyReLU(0.1), in place at inference (every caller passes a fresh tensor)."""
    if torch.is_grad_enabled():
        return nn.functional.leaky_relu(x, 0.1)
    return nn.functional.leaky_relu_(x, 0.1)


@dataclass
class NormSplit:
    """The reference cloud's share of every GroupNorm's statistics, so that the source alone can be run again
    (a rotation search turns only the source) and normalised as if the reference were still in the batch.

    Recording (``moments`` empty): each GroupNorm, in call order, appends the per-group (count, mean, M2) of its
    first ``ref_rows[N]`` rows (N: the rows it sees; the reference's rows at that pyramid level), and normalises as
    usual. Replaying: each GroupNorm sees the source's rows only and combines them with the next recorded moments
    (Chan et al.'s pairwise update, in float64)."""

    ref_rows: dict[int, int]
    moments: list[tuple[float, torch.Tensor, torch.Tensor]] = field(default_factory=list)
    replaying: bool = False
    position: int = 0


_NORM_SPLIT: ContextVar[NormSplit | None] = ContextVar("hybridpoint_norm_split", default=None)


@contextmanager
def norm_split(split: NormSplit | None) -> Iterator[None]:
    """GroupNorms inside record into / replay from ``split`` (None: the plain batch statistics)."""
    token = _NORM_SPLIT.set(split)
    try:
        yield
    finally:
        _NORM_SPLIT.reset(token)


def _reference_moments(x: torch.Tensor, squares: torch.Tensor, mean: torch.Tensor, rows: int,
                       groups: int) -> tuple[float, torch.Tensor, torch.Tensor]:
    """(count, mean (G,), sum of squared deviations (G,)) of the first ``rows`` rows of x per channel group, in
    float64, from the squared deviations from the batch ``mean`` (G,) already computed (M2 shifted to the rows' own
    mean): two column sums, no new temporaries."""
    width = x.shape[1] // groups
    count = rows * width
    own_mean = _wide(x[:rows].sum(0).view(groups, width).sum(1)) / count
    about_batch = _wide(squares[:rows].sum(0).view(groups, width).sum(1))
    return float(count), own_mean, about_batch - count * (own_mean - _wide(mean)).square()


def _wide(t: torch.Tensor) -> torch.Tensor:
    """float64 for combining statistics (float32 on MPS, which has no float64)."""
    return t.to(torch.float32 if t.device.type == "mps" else torch.float64)


class GroupNorm(nn.Module):
    """GroupNorm over the points of the stacked batch (ref and src together, as the reference)."""

    def __init__(self, num_groups: int, num_channels: int):
        super().__init__()
        self.norm = nn.GroupNorm(num_groups, num_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C) -> (N, C).

        ``nn.GroupNorm`` on the (1, C, N) transpose, computed on the (N, C) layout directly: the transposed copies
        in and out, and its strided reduction, cost several times the normalisation itself. Two passes (mean, then
        the centred squares) with torch's pairwise sums keep float32 round-off at the native kernel's level."""
        n, c = x.shape
        groups, width = self.norm.num_groups, c // self.norm.num_groups
        mean = x.sum(0).view(groups, width).sum(1) / (n * width)  # (G,) over all N points of the batch
        centred = x - mean.repeat_interleave(width)
        squares = centred * centred if torch.is_grad_enabled() else centred.square_()
        m2 = squares.sum(0).view(groups, width).sum(1)  # (G,)
        var = m2 / (n * width)
        split = _NORM_SPLIT.get()
        if split is not None and split.replaying:  # x: the source's rows; the reference's are recorded
            mean, var = _with_recorded(split, n * width, mean, m2)
        elif split is not None:
            split.moments.append(_reference_moments(x, squares, mean, split.ref_rows[n], groups))
        scale = (var + self.norm.eps).rsqrt().repeat_interleave(width) * self.norm.weight  # (C,)
        shift = self.norm.bias - mean.repeat_interleave(width) * scale
        return torch.addcmul(shift, x, scale)


def _with_recorded(split: NormSplit, count: float, mean: torch.Tensor, m2: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, var) per group of [the next recorded reference rows, these ``count`` values] (Chan's update)."""
    n_ref, mean_ref, m2_ref = split.moments[split.position]
    split.position += 1
    n = n_ref + count
    delta = _wide(mean) - mean_ref
    combined_mean = mean_ref + delta * (count / n)
    var = (m2_ref + _wide(m2) + delta.square() * (n_ref * count / n)) / n
    return combined_mean.to(mean.dtype), var.to(mean.dtype)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> (LeakyReLU 0.1)."""

    def __init__(self, in_channels: int, out_channels: int, group_norm: int, has_relu: bool = True):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)
        self.norm = GroupNorm(group_norm, out_channels)
        self.has_relu = has_relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.mlp(x))
        return _leaky_relu(x) if self.has_relu else x


class LastUnaryBlock(nn.Module):
    """A plain linear layer (the last decoder)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x)


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU (the first block)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 group_norm: int, local_frames: bool = False):
        super().__init__()
        self.KPConv = KPConv(in_channels, out_channels, kernel_size, radius, sigma, local_frames=local_frames)
        self.norm = GroupNorm(group_norm, out_channels)

    def forward(self, s_feats, q_points, s_points, neighbor_indices, normals=None):
        x = self.norm(self.KPConv(s_feats, q_points, s_points, neighbor_indices, normals))
        return _leaky_relu(x)


class ResidualBlock(nn.Module):
    """Bottleneck residual KPConv block; strided blocks max-pool the shortcut over the neighbour row."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 group_norm: int, strided: bool = False, local_frames: bool = False):
        super().__init__()
        mid = out_channels // 4
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid, group_norm) if in_channels != mid else nn.Identity()
        self.KPConv = KPConv(mid, mid, kernel_size, radius, sigma, local_frames=local_frames)
        self.norm_conv = GroupNorm(group_norm, mid)
        self.unary2 = UnaryBlock(mid, out_channels, group_norm, has_relu=False)
        if in_channels != out_channels:
            self.unary_shortcut = UnaryBlock(in_channels, out_channels, group_norm, has_relu=False)
        else:
            self.unary_shortcut = nn.Identity()

    def forward(self, s_feats, q_points, s_points, neighbor_indices, normals=None):
        x = self.unary1(s_feats)
        x = self.KPConv(x, q_points, s_points, neighbor_indices, normals)
        x = _leaky_relu(self.norm_conv(x))
        x = self.unary2(x)
        shortcut = maxpool(s_feats, neighbor_indices) if self.strided else s_feats
        shortcut = self.unary_shortcut(shortcut)
        return _leaky_relu(x + shortcut if torch.is_grad_enabled() else x.add_(shortcut))


def maxpool(x: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """Max over each neighbour row; the zero padding row takes part (reference quirk). (N, C) -> (M, C)."""
    padded = torch.cat([x, x.new_zeros((1, x.shape[1]))], 0)
    if torch.is_grad_enabled() and padded.requires_grad:
        return gather_rows(padded, neighbor_indices).amax(1)  # (M, H, C) -> (M, C)
    # Inference: gather and reduce row blocks of ~2 MB, which stay in the core's cache (2x faster than one
    # gather, or a running max over the columns; same bits).
    out = x.new_empty((neighbor_indices.shape[0], x.shape[1]))
    rows = max(1, _CACHE_FLOATS // (neighbor_indices.shape[1] * x.shape[1] or 1))
    for start in range(0, neighbor_indices.shape[0], rows):
        idx = neighbor_indices[start:start + rows]
        torch.amax(gather_rows(padded, idx), 1, out=out[start:start + rows])
    return out


def nearest_upsample(x: torch.Tensor, upsample_indices: torch.Tensor) -> torch.Tensor:
    """Features of the nearest coarse point (column 0); zero where none is within range. (N, C) -> (M, C)."""
    padded = torch.cat([x, x.new_zeros((1, x.shape[1]))], 0)
    return torch.index_select(padded, 0, upsample_indices[:, 0])  # (M, C): column 0, the nearest
