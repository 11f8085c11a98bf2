"""RANSAC over point correspondences: the paper's "pose2" column (RANSAC-1k, ARCHITECTURE.md §6).

Hypotheses are drawn from one seeded generator, chunk by chunk, and fitted and scored per chunk (batched
float64 Kabsch via :func:`weighted_procrustes`, batched residuals); the chunk size depends only on the number
of correspondences, so the first k hypotheses depend only on the seed, not on ``num_iterations`` or an early
stop. The best one is refitted by least squares on its
inliers.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import ConfigError, PointCloudError, RegistrationError
from ..geometry import apply_transform
from .procrustes import weighted_procrustes

_CHUNK_ELEMENTS = 2_000_000  # hypotheses x correspondences scored at once (~18 MB of float64 + bool)
_DEGENERATE_RATIO = 1e-6  # collinear: 2nd singular value < ratio * 1st (k = 3: area < ratio * edge²)


def _draw_samples(rng: np.random.Generator, num_points: int, num_samples: int, sample_size: int) -> np.ndarray:
    """(num_samples, sample_size) int64 indices, each row uniform without replacement.

    Draw k is uniform over the ``num_points - k`` unused indices, mapped onto them by stepping past the
    earlier draws in ascending order.
    """
    samples = np.empty((num_samples, sample_size), dtype=np.int64)
    for k in range(sample_size):
        draw = rng.integers(0, num_points - k, size=num_samples)
        for taken in np.sort(samples[:, :k], axis=1).T:
            draw += draw >= taken
        samples[:, k] = draw
    return samples


def _chunk_size(num_correspondences: int) -> int:
    """Hypotheses per chunk: 400 for 5,000 correspondences; bounded so that small problems do few large steps."""
    return min(8192, max(64, _CHUNK_ELEMENTS // num_correspondences))


def _non_degenerate(points: torch.Tensor) -> torch.Tensor:
    """(S, k, 3) samples -> (S,) bool, False where the k points are (nearly) collinear or coincident."""
    if points.shape[1] == 3:  # |(b - a) x (c - a)| against the squared longer edge: no batched SVD needed
        u, v = points[:, 1] - points[:, 0], points[:, 2] - points[:, 0]
        scale = torch.maximum((u * u).sum(1), (v * v).sum(1))
        return torch.linalg.vector_norm(torch.linalg.cross(u, v), dim=1) > _DEGENERATE_RATIO * scale
    singular = torch.linalg.svdvals(points - points.mean(dim=1, keepdim=True))
    return singular[:, 1] > _DEGENERATE_RATIO * singular[:, 0]


def _inliers(transforms: torch.Tensor, ref: torch.Tensor, src: torch.Tensor, threshold: float) -> torch.Tensor:
    """(H, 4, 4) transforms -> (H, C) bool mask of ``|R src + t - ref| < threshold``, exact residuals."""
    residuals = apply_transform(src.unsqueeze(0), transforms) - ref.unsqueeze(0)
    return (residuals * residuals).sum(dim=-1) < threshold * threshold


def _correspondence_features(ref: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """(17, C) contiguous features ``[vec(r s^T), s, r, |s|² + |r|², 1]`` for :func:`_inliers_batched`."""
    outer = (ref.unsqueeze(2) * src.unsqueeze(1)).reshape(-1, 9)
    norms = (src * src).sum(1, keepdim=True) + (ref * ref).sum(1, keepdim=True)
    return torch.cat([outer, src, ref, norms, torch.ones_like(norms)], dim=1).T.contiguous()


def _inliers_batched(transforms: torch.Tensor, features: torch.Tensor, threshold: float) -> torch.Tensor:
    """Same as :func:`_inliers` through one (H, 17) @ (17, C) product (about 10x faster than (H, C, 3) residuals).

    ``|R s + t - r|² = -2 vec(R)·vec(r s^T) + 2 (R^T t)·s - 2 t·r + |s|² + |r|² + |t|²``; in float64 the
    cancellation error (~1e-16 x squared coordinates) is far below any useful threshold².
    """
    R, t = transforms[:, :3, :3], transforms[:, :3, 3]
    Rt_t = (R.transpose(1, 2) @ t.unsqueeze(2)).squeeze(2)
    ones = torch.ones_like(t[:, :1])
    t_norm = (t * t).sum(1, keepdim=True)
    coefficients = torch.cat([-2.0 * R.reshape(-1, 9), 2.0 * Rt_t, -2.0 * t, ones, t_norm], dim=1)
    return coefficients @ features < threshold * threshold


def _validate(ref: torch.Tensor, src: torch.Tensor, scores: torch.Tensor | None, sample_size: int) -> None:
    if ref.ndim != 2 or ref.shape[1] != 3 or ref.shape != src.shape:
        shapes = f"{tuple(ref.shape)} and {tuple(src.shape)}"
        raise PointCloudError(f"correspondences must be two (C, 3) arrays, got {shapes}")
    if not (torch.isfinite(ref).all() and torch.isfinite(src).all()):
        raise PointCloudError("correspondences contain NaN or Inf")
    if len(ref) < sample_size:
        raise RegistrationError(f"RANSAC needs at least {sample_size} correspondences, got {len(ref)}")
    if scores is not None and scores.shape != (len(ref),):
        raise PointCloudError(f"scores must have shape ({len(ref)},), got {tuple(scores.shape)}")
    if scores is not None and not (torch.isfinite(scores).all() and (scores >= 0).all()):
        raise PointCloudError("scores must be finite and non-negative")


def ransac_registration(
    ref_corr: np.ndarray | torch.Tensor,
    src_corr: np.ndarray | torch.Tensor,
    inlier_threshold: float,
    num_iterations: int = 1000,
    sample_size: int = 3,
    confidence: float | None = None,
    seed: int | None = None,
    scores: np.ndarray | torch.Tensor | None = None,
) -> tuple[np.ndarray | torch.Tensor, np.ndarray | torch.Tensor]:
    """Robust rigid transform from putative correspondences ``ref_corr[i] <-> src_corr[i]``.

    Args:
        ref_corr, src_corr: (C, 3) corresponding points, NumPy or torch (any device).
        inlier_threshold: a correspondence is an inlier if ``|T src - ref| < inlier_threshold`` (metres).
        num_iterations: number of hypotheses (the paper's RANSAC-1k: 1,000).
        sample_size: correspondences per hypothesis (>= 3).
        confidence: if given (0 < confidence < 1), stop once ``num_iterations`` or the standard bound
            ``log(1 - confidence) / log(1 - w^sample_size)`` hypotheses (w = best inlier ratio) are scored.
        seed: seed of the sampling generator (None: fresh entropy).
        scores: (C,) non-negative correspondence weights: a hypothesis is ranked by the summed score of its
            inliers (None: by inlier count) and the final refit is weighted by them.

    Returns:
        ``(T, inlier_mask)``: (4, 4) float64 transform src -> ref and (C,) bool inliers of ``T``, as torch
        tensors on the input device if ``ref_corr`` is a tensor, else NumPy arrays.

    Raises:
        RegistrationError: fewer than ``sample_size`` correspondences, or every sample degenerate.
        PointCloudError: bad shapes, NaN/Inf.
        ConfigError: invalid iteration count, sample size, threshold or confidence.
    """
    if sample_size < 3 or num_iterations < 1 or not inlier_threshold > 0:
        raise ConfigError("RANSAC needs sample_size >= 3, num_iterations >= 1 and inlier_threshold > 0")
    if confidence is not None and not 0 < confidence < 1:
        raise ConfigError(f"RANSAC confidence must be in (0, 1), got {confidence}")
    as_torch = isinstance(ref_corr, torch.Tensor)
    device = ref_corr.device if as_torch else torch.device("cpu")
    ref, src = (torch.as_tensor(x, dtype=torch.float64, device=device) for x in (ref_corr, src_corr))
    weights = None if scores is None else torch.as_tensor(scores, dtype=torch.float64, device=device)
    _validate(ref, src, weights, sample_size)

    rng = np.random.default_rng(seed)
    features = _correspondence_features(ref, src)
    required, best_quality, best_transform = num_iterations, -1.0, None
    chunk_size = _chunk_size(len(ref))
    for start in range(0, num_iterations, chunk_size):
        if start >= required:
            break
        size = min(chunk_size, num_iterations - start)
        chunk = torch.from_numpy(_draw_samples(rng, len(ref), size, sample_size)).to(device)
        src_sample, ref_sample = src[chunk], ref[chunk]  # (H, k, 3)
        valid = _non_degenerate(src_sample) & _non_degenerate(ref_sample)
        if not valid.any():
            continue
        transforms = weighted_procrustes(src_sample[valid], ref_sample[valid], eps=0.0)
        mask = _inliers_batched(transforms, features, inlier_threshold)
        quality = torch.count_nonzero(mask, dim=1).double() if weights is None else mask.double() @ weights
        index = int(torch.argmax(quality))  # first maximum: the earliest hypothesis wins ties
        if quality[index] > best_quality:
            best_quality, best_transform = float(quality[index]), transforms[index]
            if confidence is not None:
                ratio = float(mask[index].double().mean())
                required = _required_iterations(ratio, sample_size, confidence, num_iterations)
    if best_transform is None:
        raise RegistrationError("every RANSAC sample is degenerate (collinear or coincident correspondences)")

    transform, mask = _refit(best_transform, ref, src, weights, inlier_threshold)
    if as_torch:
        return transform, mask
    return transform.cpu().numpy(), mask.cpu().numpy()


def _required_iterations(ratio: float, sample_size: int, confidence: float, cap: int) -> int:
    if ratio >= 1.0:
        return 1
    good = ratio**sample_size
    if good <= 0.0:
        return cap
    return min(cap, math.ceil(math.log(1.0 - confidence) / math.log1p(-good)))


def _refit(
    transform: torch.Tensor, ref: torch.Tensor, src: torch.Tensor, weights: torch.Tensor | None, threshold: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares refit on the inliers of ``transform``; kept only if its quality is not lower."""
    mask = _inliers(transform[None], ref, src, threshold)[0]
    fit_weights = mask.double() if weights is None else mask.double() * weights
    if int(mask.sum()) < 3 or float(fit_weights.sum()) <= 0.0:
        return transform, mask
    refit = weighted_procrustes(src, ref, fit_weights, eps=0.0)
    refit_mask = _inliers(refit[None], ref, src, threshold)[0]
    quality = (lambda m: float(m.sum())) if weights is None else (lambda m: float(m.double() @ weights))
    if quality(refit_mask) >= quality(mask):
        return refit, refit_mask
    return transform, mask
