"""How the parity tests judge a result against vectors made on another CPU: one table of tolerances, each
with the reason for its size, the conditioning-scaled tolerances of the ill-conditioned quantities, and the
comparison helpers for discrete outputs (top-k lists, masks).

Mirrors ``../shared/parity/README.md`` §4. ``U32``/``U64`` are the unit round-offs (half an ulp at 1.0). A
tolerance is the size of the round-off the computation can produce on a different SIMD width / BLAS kernel,
not what happens to pass; where a quantity is ill-conditioned the tolerance is scaled by its conditioning, and
where it is not determined at all (a rotation fitted to collinear points) the tests judge what is determined.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)
EPS64 = float(np.finfo(np.float64).eps)
U32, U64 = EPS32 / 2, EPS64 / 2


@dataclass(frozen=True)
class Tol:
    rtol: float
    atol: float
    reason: str


TOLERANCES: dict[str, Tol] = {
    "features": Tol(1e-4, 1e-4, "KPConv/GroupNorm/matmul summation order differs between kernels; GroupNorm pools "
                                "~1e4 points (README §4)"),
    "transformer": Tol(1e-4, 1e-4, "attention softmax over <= 400 nodes after 6 layers of float32 matmuls "
                                   "(README §4)"),
    "coarse_scores": Tol(1e-4, 1e-9, "dual-normalised exp(-d²): worst case 2·γ_256 (d² from a 256-dim dot) "
                                     "+ 2·γ_400 (row and column sums) = 7.9e-5 relative; atol for exact zeros"),
    "coarse_tie": Tol(1e-5, 0.0, "near-tie width for top-k order/cut: rms round-off of the same score, "
                                 "~(2√256 + 2√400)·u = 4e-6, ×2.5; the median gap between scores is 1e-4"),
    "sm_eig": Tol(1e-4, 1e-6, "10 float32 power iterations against the same in float64 on the same M; M's own "
                              "difference (sm_compat below) is carried through those float64 iterations, not "
                              "bounded by this (unconverged, they amplify it: 8e-4 relative seen); README §4"),
    "sm_tie": Tol(1e-5, 0.0, "near-tie width for the SM top-10 % cut on the eigenvector (same size as sm_eig's "
                             "round-off floor, well below its median gap)"),
    "sinkhorn": Tol(2e-4, 0.0, "log-domain, |Δ| <= 2e-4·max(1,|v|): 100 iterations of float32 logsumexp; an "
                               "independent float64 implementation differs by 1.2e-5 (README §4)"),
    "corr_scores": Tol(1e-4, 1e-6, "exp of Sinkhorn log-probabilities known to ~1e-4 (above) -> relative 1e-4"),
    "lgr_rotation_cap": Tol(0.0, 1e-3, "LGR: parameters compared (to their conditioning-scaled bound) only where "
                                       "that bound is < 1e-3 (0.06°); beyond, the rotation is barely determined "
                                       "and the fit (always checked) is what is"),
    "grid_points_3dmatch": Tol(0.0, 1e-6, "float32 barycentres summed in another order: a few u·|p| with |p| <= "
                                          "3.5 m (README §4)"),
    "grid_points_kitti": Tol(0.0, 1e-5, "the same with coordinates up to 80 m (README §4)"),
    "gt_overlaps": Tol(1e-6, 0.0, "ratios of small integers (README §4)"),
    "losses": Tol(1e-5, 0.0, "sums of float32 terms over the stored output dict (README §4)"),
    "loss_gradients": Tol(1e-4, 1e-7, "circle-loss gradients: float32 logsumexp over <= 180 pairs of unit "
                                      "features, each entry a sum of ~1e2 terms; atol for entries near 0"),
    "procrustes_units": Tol(0.0, 1e-5, "README §4; the unit problems have well-spread random points, so the "
                                       "3×3 SVD is well-conditioned and 1e-5 is ~100 ulps of round-off"),
}

# Per-entry bounds (functions below); the constants are how many round-offs each step contributes.
LAMBDA3_K64 = 8  # 3×3 LAPACK SVD: backward error p(3)·u64·‖C‖ = p(3)·u64·λ1, p(3) small; ×2 machines
LAMBDA3_K32 = 8  # relative: 1/|d| (3-term float32 sum + sqrt + reciprocal, <= 3 ulp) and the weight sum (<= 4 ulp)
DIST_K = 16  # |x|² - 2x·y + |y|² in float32: <= 8u(|x|²+|y|²) on each machine, two machines
DIST_ULP = 2  # torch's float32 sqrt is not always correctly rounded (1 ulp), on each machine
PROCRUSTES_EPS = 1e-5  # weighted_procrustes' weight normalisation Σw + eps (the reference's)
SM_K = 8  # |s_i - s_j| in float32: difference, 3 squares, 3-term sum, sqrt <= 4 ulp of the distance; two machines


def eigenvalue_atol(lambdas: np.ndarray) -> np.ndarray:
    """(N, 3) |Δλ| bounds of (N, 3) descending ISS eigenvalues: an absolute SVD part ∝ λ1 (λ3 of a
    rank-deficient neighbourhood is pure round-off of size u64·λ1, README §5) and a relative part for the float32
    weights (relative weight changes move every eigenvalue of a PSD sum by at most the same relative amount)."""
    return LAMBDA3_K64 * U64 * lambdas[:, :1] + LAMBDA3_K32 * U32 * np.abs(lambdas)


def lambda3_atol(lambdas: np.ndarray) -> np.ndarray:
    """(N,) the λ3 column of :func:`eigenvalue_atol`."""
    return eigenvalue_atol(lambdas)[:, 2]


def expanded_distance_atol(grid: np.ndarray, salient: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(M,) bound on the float32 nearest distance ``sqrt(|x|²-2x·y+|y|²)`` of each grid point to the salient
    points: cancellation makes its error ∝ (|x|²+|y|²)/d, not ∝ d (one ulp at 64 m is 4e-6 m)."""
    g, s = grid.astype(np.float64), salient.astype(np.float64)
    nearest = np.argmin(((g[:, None] - s[None]) ** 2).sum(-1), axis=1)
    mag = (g**2).sum(1) + (s[nearest] ** 2).sum(1)
    d = np.maximum(dist.astype(np.float64), np.sqrt(DIST_K * U32 * mag))  # d² itself is only known to that
    return DIST_K * U32 * mag / (2 * d) + DIST_ULP * np.spacing(np.abs(dist).astype(np.float32)).astype(np.float64)


def sm_compatibility_atol(corr: np.ndarray, inlier_threshold: float = 0.1) -> np.ndarray:
    """(n, n) bound on ``M_ij = max(0, 4.5 - Δ²/(2σ²))``, Δ = |s_i-s_j| - |r_i-r_j|, from (n, 6) [src, ref]:
    |δM| = |Δ|/σ²·|δΔ| with |δΔ| <= SM_K·u32·(|s_i-s_j| + |r_i-r_j|); one ulp at 64 m moves M by 6e-4."""
    sigma = inlier_threshold / 3.0
    c = corr.astype(np.float64)
    ds = np.linalg.norm(c[:, None, :3] - c[None, :, :3], axis=-1)
    dr = np.linalg.norm(c[:, None, 3:] - c[None, :, 3:], axis=-1)
    delta = np.minimum(np.abs(ds - dr), 3 * sigma)  # outside 3σ the clamp makes M exactly 0 on both sides
    ddelta = SM_K * U32 * (ds + dr)
    return (delta + ddelta) / sigma**2 * ddelta + 4 * U32 * 4.5


@dataclass(frozen=True)
class ProcrustesConditioning:
    rotation_atol: float  # bound on |ΔR| (entries); inf when the rotation is undetermined
    translation_atol: float  # bound on |Δt| (m)
    centroid: np.ndarray  # the fit's (shrunk) weighted src centroid s̄, which every fit maps onto r̄
    centroid_atol: float  # bound on |Δ(R s̄ + t)| (m): determined however ill-conditioned R is
    h_error: float  # bound on |δH| (m²)
    rounding: float  # float32 rounding of one transformed point (m)
    singular_values: np.ndarray  # of the weighted cross-covariance H

    def fit_atol(self, rms: float) -> float:
        """Bound on |Δ fit| (m²) between two machines, valid however ill-conditioned the rotation: each result
        is within ``2·|R̂ - R*|_F·|δH| <= 4√3·|δH|`` of the optimum (the objective is linear in R with
        gradient H), and rounding the transform moves residuals of rms ``rms`` by ``rounding``."""
        return 2 * 4 * np.sqrt(3) * self.h_error + 2 * (2 * self.rounding * rms + self.rounding**2)


def procrustes_conditioning(src: np.ndarray, ref: np.ndarray, weights: np.ndarray, scale: float
                            ) -> ProcrustesConditioning:
    """Round-off bounds of a float32 weighted Procrustes fit of (n, 3) ``src`` onto ``ref`` (``scale``: the
    largest coordinate magnitude).

    ``H = Σ w (s-s̄)(r-r̄)^T`` is known to ``|δH| ≈ u·(σ1 + scale·(ρs + ρr))`` (the 3×3 SVD, and centring
    coordinates of size ``scale``; ρ = weighted rms spread). The rotation moves by ``|δH| / (σ2 + det·σ3)``,
    the smallest sum of two effective singular values: 0 for collinear or coincident points, and small for
    a patch whose *ref* points are degenerate even when its src spread is not. The translation moves by that
    times ``|s̄|``, but the image of the centroid, ``R s̄ + t = r̄``, only by the round-off of the two weighted
    centroid sums (<= γ_n·scale each, on each machine) and of ``t``.
    """
    w = weights.astype(np.float64) / (float(weights.sum()) + PROCRUSTES_EPS)
    s, r = src.astype(np.float64), ref.astype(np.float64)
    cs, cr = w @ s, w @ r
    ds, dr = s - cs, r - cr
    h = (w[:, None] * ds).T @ dr
    u, sv, vt = np.linalg.svd(h)
    det = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    gap = max(sv[1] + det * sv[2], 0.0)
    rho = np.sqrt(w @ (ds**2).sum(1)) + np.sqrt(w @ (dr**2).sum(1))
    dh = U32 * (sv[0] + scale * rho)
    rot = dh / gap if gap > 0 else np.inf
    centroid_atol = 2 * 2 * (len(s) + 4) * U32 * scale
    trans = rot * np.linalg.norm(cs) + centroid_atol
    return ProcrustesConditioning(float(rot), float(trans), cs, float(centroid_atol), float(dh), 3 * U32 * scale, sv)


def weighted_fit(transform: np.ndarray, src: np.ndarray, ref: np.ndarray, weights: np.ndarray) -> float:
    """Mean weighted squared residual ``Σ w |R s + t - r|² / Σ w`` (m²), in float64."""
    t = transform.astype(np.float64)
    res = ref.astype(np.float64) - src.astype(np.float64) @ t[:3, :3].T - t[:3, 3]
    w = weights.astype(np.float64)
    return float(w @ (res**2).sum(1) / max(w.sum(), 1e-300))


# ------------------------------------------------------------------------------------------ comparison helpers


def assert_within(actual, desired, atol, what: str = "") -> None:
    """|actual - desired| <= atol element-wise (atol broadcastable), with the worst ratio in the message."""
    a, d = np.asarray(actual, np.float64), np.asarray(desired, np.float64)
    assert a.shape == d.shape, f"{what}: shape {a.shape} != {d.shape}"
    err = np.abs(a - d)
    bound = np.broadcast_to(np.asarray(atol, np.float64), err.shape)
    bad = err > bound
    if bad.any():
        i = np.unravel_index(np.argmax(np.where(bound > 0, err / np.maximum(bound, 1e-300), np.inf)), err.shape)
        raise AssertionError(f"{what}: {int(bad.sum())} of {err.size} entries beyond their bound; worst at {i}: "
                             f"|{a[i]!r} - {d[i]!r}| = {err[i]:.3g} > {bound[i]:.3g}")


def _score(scores, item) -> float:
    return float(scores[item])


@dataclass(frozen=True)
class Allowed:
    """Differences a comparison accepted as genuine near-ties (0 and 0 on the machine the vectors came from)."""

    set_differences: int
    order_swaps: int

    def __str__(self) -> str:
        return f"{self.set_differences} set difference(s), {self.order_swaps} swapped pair(s) allowed as near-ties"


def assert_topk_equivalent(ours: Sequence, ref: Sequence, scores: Mapping | np.ndarray, rtol: float,
                           atol: float | Mapping | np.ndarray = 0.0, exact: bool = False, what: str = ""
                           ) -> Allowed:
    """Two ranked selections (best first) agree up to near-ties of their deciding scores.

    ``ours`` / ``ref``: sequences of hashable items (indices, or tuples of indices); ``scores[item]``: the
    deciding score of every item of either list. An item in one list only is allowed when its score is within
    the tie width of the cut (the lowest score kept by ``ref``); a pair in opposite order when their scores are
    within the tie width of each other. Tie width of a and b: ``rtol·max(|s_a|, |s_b|) + atol_a + atol_b``
    (``atol`` a scalar or per item). ``exact``: no difference allowed at all (the vectors' own machine).
    Returns what was allowed (and prints it, for ``pytest -rP``).
    """
    ours, ref = [_key(x) for x in ours], [_key(x) for x in ref]
    assert len(ours) == len(ref), f"{what}: {len(ours)} selected, reference {len(ref)}"
    if exact:
        assert ours == ref, f"{what}: selections differ on the machine the vectors came from"
        return Allowed(0, 0)
    a_of = (lambda it: float(atol[it])) if hasattr(atol, "__getitem__") else (lambda it: float(atol))  # noqa: E731

    def width(x, y) -> float:
        sx, sy = _score(scores, x), _score(scores, y)
        return rtol * max(abs(sx), abs(sy)) + a_of(x) + a_of(y)

    cut = min(ref, key=lambda it: _score(scores, it)) if ref else None
    only = (set(ours) - set(ref)) | (set(ref) - set(ours))
    for item in only:
        gap = abs(_score(scores, item) - _score(scores, cut))
        assert gap <= width(item, cut), (f"{what}: {item} selected by one side only, score {_score(scores, item)!r} "
                                         f"is {gap:.3g} from the cut {_score(scores, cut)!r}: not a near-tie")
    common = [x for x in ref if x not in only]
    pos = {x: i for i, x in enumerate(x for x in ours if x not in only)}
    rank = np.array([pos[x] for x in common])
    s = np.array([_score(scores, x) for x in common])
    swaps = 0
    if len(common) > 1:
        inv = np.triu(rank[:, None] > rank[None, :], 1)  # i before j in ref, after j in ours
        for i, j in zip(*np.nonzero(inv)):
            gap = abs(s[i] - s[j])
            assert gap <= width(common[i], common[j]), (
                f"{what}: {common[i]} and {common[j]} in opposite order, scores {s[i]!r} / {s[j]!r} differ by "
                f"{gap:.3g}: not a near-tie")
            swaps += 1
    allowed = Allowed(len(only), swaps)
    print(f"{what}: {allowed}")
    return allowed


def _key(x):
    return tuple(np.asarray(x).tolist()) if np.ndim(x) else np.asarray(x).item()


def assert_mask_equivalent(ours: np.ndarray, ref: np.ndarray, values: np.ndarray, threshold: float,
                           atol: float | np.ndarray, exact: bool = False, what: str = "") -> int:
    """Two boolean masks from one threshold test agree except where ``|values - threshold| <= atol``.

    ``values``: the tested quantity (the reference's stored value where there is one); ``atol``: its round-off
    bound, scalar or per entry. Returns (and prints) the number of disagreements allowed.
    """
    ours, ref = np.asarray(ours, bool), np.asarray(ref, bool)
    assert ours.shape == ref.shape, f"{what}: shape {ours.shape} != {ref.shape}"
    differ = ours != ref
    if exact:
        assert not differ.any(), f"{what}: {int(differ.sum())} entries differ on the machine the vectors came from"
        return 0
    margin = np.abs(np.asarray(values, np.float64) - threshold)
    bound = np.broadcast_to(np.asarray(atol, np.float64), margin.shape)
    bad = differ & (margin > bound)
    assert not bad.any(), (f"{what}: {int(bad.sum())} entries differ away from the threshold {threshold} "
                           f"(first {np.argwhere(bad)[:5].tolist()}, margins {margin[bad][:5]} > {bound[bad][:5]})")
    print(f"{what}: {int(differ.sum())} disagreement(s) allowed within round-off of the threshold")
    return int(differ.sum())
