"""The passes of one ``register`` call: the first one and, when it is not decisive, a rotation search's.

:mod:`.registration.rotation_search` plans which source rotations to try, :mod:`.registration.confidence`
judges each estimate; this module runs them. A pass turns the source (:func:`search_turned`: the pyramid is
shared, only the source coordinates turn, and the reference's backbone rows come from the first pass) or, for
a rotation-invariant model, turns it and voxelises it again (:func:`search_resampled`), maps the estimate back
to the unturned source, and the most confident pass is kept (:class:`Search`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from .config import Config
from .geometry import apply_transform, inverse_transform
from .model.backbone import ReferenceCache
from .model.hybridpoint import HybridPoint
from .registration import confidence as C
from .registration import rotation_search as rs
from .registration.confidence import Assessment, Assessor
from .registration.metrics import relative_rotation_error


@dataclass
class Estimate:
    """One pass of the network (model frame): transform src → ref, correspondences, raw outputs."""

    transform: np.ndarray
    ref_corr: np.ndarray
    src_corr: np.ndarray
    scores: np.ndarray
    out: Any  # the model's PairOutput
    failed: str
    search_rotation: np.ndarray = field(default_factory=lambda: np.eye(4))

    def composed(self, M: np.ndarray) -> "Estimate":
        """The estimate for the unrotated source when the network saw ``M @ src`` (M (4, 4) rigid)."""
        M_inv = inverse_transform(M)
        return Estimate(self.transform @ M, self.ref_corr, apply_transform(self.src_corr, M_inv), self.scores,
                        self.out, self.failed, M)


def estimate(model: HybridPoint, batch: dict, timings: dict, num_correspondences: int | None, estimator: str,
             ransac_iterations: int, seed: int | None, reference: ReferenceCache | None = None) -> Estimate:
    """One network pass over ``batch`` (one [ref, src] pair), then the estimator (LGR's transform, or RANSAC over
    the correspondences)."""
    cfg = model.cfg
    with torch.inference_mode():
        out = model(batch, timings=timings, reference=reference)[0]
    # The point-to-node partition feeds the node matching: report it there.
    timings["coarse_matching"] = timings.get("coarse_matching", 0.0) + timings.pop("patches", 0.0)
    np_ = lambda x: x.detach().cpu().numpy().astype(np.float64)  # noqa: E731
    ref_corr, src_corr = np_(out.registration.ref_corr_points), np_(out.registration.src_corr_points)
    scores = out.registration.corr_scores.detach().cpu().numpy()
    transform = np_(out.registration.transform)
    failed = out.failed or ""
    if num_correspondences is not None and len(scores) > num_correspondences:
        top = np.argsort(-scores, kind="stable")[:num_correspondences]
        ref_corr, src_corr, scores = ref_corr[top], src_corr[top], scores[top]
    if estimator == "ransac" and not failed:
        from .registration.ransac import ransac_registration

        t0 = time.perf_counter()
        transform, _ = ransac_registration(ref_corr, src_corr, cfg.fine.acceptance_radius, ransac_iterations,
                                           seed=seed)
        timings["ransac"] = timings.get("ransac", 0.0) + time.perf_counter() - t0
    if not np.all(np.isfinite(transform)):
        transform, failed = np.eye(4), failed or "non-finite transform"
    return Estimate(transform, ref_corr, src_corr, scores, out, failed)


@dataclass
class Passes:
    """What every pass of one call shares: the model and the estimator's options, the call's ``timings``, the
    reference's share of the first pass (``reference``; None: none kept) and the pair's :class:`Assessor`."""

    model: HybridPoint
    timings: dict[str, float]
    num_correspondences: int | None
    estimator: str
    ransac_iterations: int
    seed: int | None
    reference: ReferenceCache | None
    assessor: Assessor

    def run(self, batch: dict, reuse_reference: bool = True) -> Estimate:
        """A pass over ``batch``; ``reuse_reference=False``: a full one (its reference rows are not the first's)."""
        return estimate(self.model, batch, self.timings, self.num_correspondences, self.estimator,
                        self.ransac_iterations, self.seed, self.reference if reuse_reference else None)

    def assess(self, e: Estimate) -> Assessment:
        t0 = time.perf_counter()
        verdict = self.assessor.assess(e.transform, e.ref_corr, e.src_corr, e.failed)
        self.timings["assessment"] = self.timings.get("assessment", 0.0) + time.perf_counter() - t0
        return verdict


_now = time.perf_counter  # the search clock's time source (a test can script it)


class SearchClock:
    """``register``'s ``search_time_limit``: whether the next search pass, taken to last as long as the last one,
    would end more than ``limit`` seconds after the clock started (None: never)."""

    def __init__(self, limit: float | None):
        self.start = _now()
        self.deadline = None if limit is None else self.start + float(limit)
        self.last, self.pass_seconds, self.stopped = self.start, 0.0, False

    def begin_preprocessing(self) -> None:
        """The clouds are read and the model loaded (one-off costs a search pass does not repeat): the estimate of
        the first search pass starts here."""
        self.last = _now()

    def begin_search(self) -> None:
        """The first pass is over: until a search pass is timed, take one to last as long as the preprocessing and
        the first pass together (a turned or resampled pass repeats at most those)."""
        self.lap()

    def lap(self) -> None:
        now = _now()
        self.pass_seconds, self.last = now - self.last, now

    def out_of_time(self) -> bool:
        if self.deadline is not None and _now() + self.pass_seconds > self.deadline:
            self.stopped = True
        return self.stopped


class Search:
    """The passes so far: the most confident estimate (``best``) with its verdict and its confidence before
    ``found_by_search`` (``best_raw``: rivals are compared on the criterion's own scale, so a first pass and a
    search pass that fit equally well are a tie), every pass's ``log`` entry and (estimate, verdict, raw
    confidence) ``candidates`` for the rival comparison."""

    def __init__(self, first: Estimate, verdict: Assessment, clock: SearchClock):
        self.best, self.verdict, self.best_raw = first, verdict, verdict.confidence
        self.log = [log_entry(np.eye(3), first, verdict, "first")]
        self.candidates: list[tuple[Estimate, Assessment, float]] = [(first, verdict, verdict.confidence)]
        self.clock, self.checking_rivals = clock, False

    def record(self, R: np.ndarray, e: Estimate, raw: Assessment, role: str, candidate: bool = True) -> None:
        """Log a search pass (the source turned by R), held to the search bar, and keep it if it is the most
        confident so far."""
        verdict = C.found_by_search(raw)
        self.log.append(log_entry(R, e, verdict, role))
        if candidate:
            self.candidates.append((e, verdict, raw.confidence))
        if verdict.confidence > self.verdict.confidence:
            self.best, self.verdict, self.best_raw = e, verdict, raw.confidence
        self.clock.lap()

    def stopped_verdict(self) -> Assessment:
        """The verdict, when the time limit stopped the search: a failure names the limit; a success whose rivals
        were still being checked is not one (confidence below 0.5), since a symmetric twin may not have been
        tried."""
        v = self.verdict
        if not self.clock.stopped:
            return v
        n = len(self.log)
        stop = f"the search stopped at search_time_limit after {n} pass{'es' if n != 1 else ''}"
        if v.success and self.checking_rivals:
            return Assessment(min(v.confidence, 0.49), False, f"{stop}, before its answer's rivals were all checked",
                              v.features)
        if v.success:
            return v
        return Assessment(v.confidence, False, f"{v.failure_reason} ({stop})", v.features)


def search_turned(s: Search, p: Passes, batch: dict, ref_pts: np.ndarray, src_pts: np.ndarray, cfg: Config,
                  space: str, mode: str, max_passes: int | None) -> None:
    """Register the source turned by the plan's rotations (follow-ups, seeds, then an answer's rivals) until the
    plan is spent, in ``auto`` mode a success has been checked against its rivals, or the clock's time limit
    would be passed."""
    if s.clock.out_of_time():  # no time for even one pass: skip the seeds' cost too
        s.checking_rivals = mode == "auto" and s.verdict.success  # a success's rival check is what the limit cut
        return
    center = src_pts.astype(np.float64).mean(axis=0)
    planes = plane_hypotheses(ref_pts, src_pts, cfg, p.timings) if space == "so3" else None
    if space == "yaw":
        seeds = ranked_yaw_turns(ref_pts, src_pts, cfg, p.timings)[:rs.RANKED_YAW_SEEDS] + rs.yaw_hypotheses()
    else:
        seeds = (planes.rotations if planes else []) + rs.so3_hypotheses(ref_pts, src_pts)
    # Ranked seeds (plane frames, yaw overlap) start a few degrees from their answer: one follow-up is enough.
    ranked = bool(planes) or space == "yaw"
    plan = rs.SearchPlan(seeds, max_followups=1 if ranked else 3,
                         max_passes=int(max_passes or (rs.PLANE_MAX_PASSES if planes else rs.MAX_PASSES)))
    first = s.best
    if ranked and not first.failed:
        # The best-ranked seed is a better bet than where a pass that did not succeed ended up: try it first.
        plan.defer_followup(first.transform[:3, :3])
    else:
        plan.follow(None if first.failed else first.transform[:3, :3])
    while True:
        if mode == "auto" and s.verdict.success and not s.checking_rivals:
            # A success that is not a decisive first pass: look for a rival before settling.
            R = s.best.transform[:3, :3]
            if planes:
                # Plane-frame rivals are exact twins of a symmetric room: no follow-ups needed.
                plan.check_only(planes.rivals(R), max_followups=0)
            else:
                plan.check_only(rs.rival_rotations(R, ref_pts, src_pts, space == "yaw"))
            s.checking_rivals = True
        if (R := plan.next()) is None or s.clock.out_of_time():
            break
        M = rs.rotation_about(R, center)
        e = p.run(rs.rotate_source(batch, R, center)).composed(M)
        s.record(R, e, p.assess(e), plan.role)
        plan.follow(None if e.failed else e.transform[:3, :3])
    s.verdict = against_rivals(s.best, s.verdict, s.best_raw, s.candidates, cfg.fine.acceptance_radius)


def search_resampled(s: Search, p: Passes, src_model_frame: np.ndarray, resample: Callable[[np.ndarray], dict],
                     max_passes: int | None) -> None:
    """Register the source turned by each of ``rotation_search.RESAMPLE_TURNS`` and voxelised again (a full pass
    each, ``resample(turned points) -> batch``): what still changes a rotation-invariant model's answer."""
    center = src_model_frame.mean(axis=0)
    for R in rs.resample_rotations()[:(max_passes or rs.MAX_PASSES) - 1]:
        if s.clock.out_of_time():
            break
        t0 = time.perf_counter()
        M = rs.rotation_about(R, center)
        batch = resample(np.ascontiguousarray(src_model_frame @ R.T + M[:3, 3], dtype=np.float32))
        p.timings["preprocess"] += time.perf_counter() - t0
        e = p.run(batch, reuse_reference=False).composed(M)
        s.record(R, e, p.assess(e), "resample", candidate=False)


def plane_hypotheses(ref_pts: np.ndarray, src_pts: np.ndarray, cfg: Config, timings: dict):
    """:func:`.registration.manhattan.plane_hypotheses` at the model's grid (None: no plane frames)."""
    from .registration import manhattan

    return _at_model_grid(manhattan.plane_hypotheses, "plane_hypotheses", ref_pts, src_pts, cfg, timings)


def ranked_yaw_turns(ref_pts: np.ndarray, src_pts: np.ndarray, cfg: Config, timings: dict) -> list[np.ndarray]:
    """:func:`.registration.manhattan.ranked_yaw_turns` at the model's grid."""
    from .registration import manhattan

    return _at_model_grid(manhattan.ranked_yaw_turns, "yaw_hypotheses", ref_pts, src_pts, cfg, timings)


def _at_model_grid(hypotheses: Any, key: str, ref_pts: np.ndarray, src_pts: np.ndarray, cfg: Config,
                   timings: dict) -> Any:
    """``hypotheses(ref, src, grid, cell)`` with the normals' grid and overlap cell in model input voxels
    (``manhattan.NORMAL_GRID`` / ``CELL``), timed as ``timings[key]``."""
    from .registration import manhattan

    t0 = time.perf_counter()
    v = cfg.pyramid.init_voxel_size
    out = hypotheses(ref_pts, src_pts, manhattan.NORMAL_GRID * v, manhattan.CELL * v)
    timings[key] = time.perf_counter() - t0
    return out


def against_rivals(best: Estimate, verdict: Assessment, best_raw: float, candidates: list,
                   acceptance_radius: float) -> Assessment:
    """``verdict`` capped by the margin of ``best_raw`` (its confidence before ``found_by_search``) over the most
    confident pass, on the same scale, that reached a distinct solution (rotation ``RIVAL_MIN_DEGREES`` away, or
    its source centroid moved 3 acceptance radii elsewhere); ``candidates``: (estimate, verdict, raw confidence)."""
    centroid = best.src_corr.mean(axis=0) if len(best.src_corr) else np.zeros(3)
    rival, rival_degrees = 0.0, 0.0
    for e, _, raw in candidates:
        degrees = relative_rotation_error(best.transform, e.transform)
        moved = np.linalg.norm(apply_transform(centroid[None], best.transform)
                               - apply_transform(centroid[None], e.transform))
        if (degrees >= C.RIVAL_MIN_DEGREES or moved > 3 * acceptance_radius) and raw > rival:
            rival, rival_degrees = raw, degrees
    return C.with_rivals(verdict, best_raw - rival, rival_degrees, compared=(rival, best_raw))


def log_entry(R: np.ndarray, e: Estimate, verdict: Assessment, role: str) -> dict[str, Any]:
    """One pass of ``result.search_log`` (the transform still in the model frame)."""
    return {"role": role, "rotation": R.tolist(), "angle": relative_rotation_error(np.eye(3), R),
            "transform": e.transform, "confidence": verdict.confidence, "success": verdict.success,
            **verdict.features}
