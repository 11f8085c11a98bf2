"""Node repeatability and patch overlap of superpoints, salient points and hybrid points (paper claim 1:
hybrid points are more repeatable and give better-overlapping patches than GeoTransformer's superpoints).

Runs on the real pairs of ``shared/data/3dmatch_mini`` (metadata ``3DMatch.pkl`` / ``3DLoMatch.pkl``, GT
``pcd0 = R @ pcd1 + t``, pcd0 = ref, pcd1 = src) with the official 3DMatch sampler config.

Per cloud (in its own frame) the pyramid is the model's: level 0 = the fragment, level i = grid subsampling of
level i-1 at ``init_voxel_size * 2**i`` (0.05, 0.1, 0.2 m). Node types (``sample_nodes``):
superpoint = level 3 (0.2 m grid); salient = ISS + NMS on level 2; hybrid = [salient; non-salient superpoints].
Src nodes and points are then mapped into the ref frame with the GT. Definitions (per fragment pair; the table
shows the mean over fragment pairs):

* ``nodes``: number of nodes per cloud (mean of ref and src).
* ``rep s->r``: share of src nodes with a ref node within ``--radius`` (0.1 m); ``rep r->s`` the reverse.
* ``rep ovl``: the same two shares averaged, counted only over nodes in the overlap, i.e. nodes with a point
  of the OTHER fragment (level 0) within ``--overlap-radius`` (0.05 m). This removes the pair's overlap ratio
  from the number (important on 3DLoMatch, 10-30 % overlap).
* ``pairs``: GT-matched node pairs = mutual nearest neighbours under the GT with distance <= ``--radius``.
* ``patch ovl``: patch = the level-1 (0.05 m) points of a cloud assigned to their nearest node of that cloud
  (all of them, no top-K cut). For a matched pair (i, j) the overlap is the mean of (a) the share of patch-i
  points that have a patch-j point within ``--patch-radius`` (0.05 m) and (b) the same from j to i; the pair's
  number is the mean over its matched node pairs (pairs without any matched node pair are left out and counted
  in the footer).
* ``ms/cloud``: wall time of ``sample_nodes`` per cloud (grid levels excluded), on whatever machine runs this.

Usage: ``.venv/bin/python benchmarks/bench_node_repeatability.py [--data DIR] [--limit N]``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from hybridpoint.config import SamplerConfig, get_config
from hybridpoint.data.grid import grid_subsample
from hybridpoint.data.hybrid import sample_nodes
from hybridpoint.data.io import read_points
from hybridpoint.utils.unpickle import load_pickle

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "3dmatch_mini"
MODES = ("superpoint", "salient", "hybrid")


def build_levels(points: np.ndarray, num_stages: int, init_voxel: float) -> list[np.ndarray]:
    """Grid pyramid of one cloud: ``num_stages`` float32 (N_i, 3) arrays, level 0 = ``points``."""
    levels = [np.ascontiguousarray(points, dtype=np.float32)]
    for i in range(1, num_stages):
        sub, _ = grid_subsample(levels[-1], np.array([len(levels[-1])]), init_voxel * 2**i, order="reference")
        levels.append(sub)
    return levels


def nodes_of(levels: list[np.ndarray], sampler: SamplerConfig, mode: str) -> tuple[np.ndarray, float]:
    """Nodes (M, 3) float32 of one cloud for ``mode`` and the seconds ``sample_nodes`` took."""
    cfg = SamplerConfig(**{**sampler.__dict__, "node_mode": mode})
    start = time.perf_counter()
    nodes, _ = sample_nodes(levels[-2], levels[-1], cfg)
    return nodes, time.perf_counter() - start


def nearest(points: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (Q,) and index (Q,) of the nearest of ``points`` for each query."""
    return cKDTree(points).query(queries)


def patch_overlaps(
    ref_f: np.ndarray, src_f: np.ndarray, ref_nodes: np.ndarray, src_nodes: np.ndarray,
    pairs: np.ndarray, radius: float,
) -> np.ndarray:
    """(P,) overlap of the matched node pairs ``pairs`` (P, 2) = (ref node, src node), src already in ref frame."""
    ref_assign = nearest(ref_nodes, ref_f)[1]
    src_assign = nearest(src_nodes, src_f)[1]
    partner_of_ref = np.full(len(ref_nodes), -1)
    partner_of_ref[pairs[:, 0]] = pairs[:, 1]
    close = cKDTree(ref_f).sparse_distance_matrix(cKDTree(src_f), radius, output_type="ndarray")
    a, b = close["i"], close["j"]
    # A close point pair counts when both points lie in the two patches of one matched node pair.
    hit = partner_of_ref[ref_assign[a]] == src_assign[b]
    ref_hit = np.zeros(len(ref_f), bool)
    src_hit = np.zeros(len(src_f), bool)
    ref_hit[a[hit]] = True
    src_hit[b[hit]] = True

    def share(assign: np.ndarray, hits: np.ndarray, nodes: np.ndarray, n: int) -> np.ndarray:
        size = np.bincount(assign, minlength=n)[nodes]
        return np.bincount(assign[hits], minlength=n)[nodes] / np.maximum(size, 1)

    ref_share = share(ref_assign, ref_hit, pairs[:, 0], len(ref_nodes))
    src_share = share(src_assign, src_hit, pairs[:, 1], len(src_nodes))
    return 0.5 * (ref_share + src_share)


def evaluate_pair(
    ref_levels: list[np.ndarray], src_levels: list[np.ndarray], rotation: np.ndarray, translation: np.ndarray,
    sampler: SamplerConfig, args: argparse.Namespace,
) -> dict[str, dict[str, float]]:
    def to_ref(p: np.ndarray) -> np.ndarray:
        return p.astype(np.float64) @ rotation.T + translation

    ref_f, src_f = ref_levels[1].astype(np.float64), to_ref(src_levels[1])
    ref_tree0, src_tree0 = cKDTree(ref_levels[0]), cKDTree(to_ref(src_levels[0]))
    out: dict[str, dict[str, float]] = {}
    for mode in MODES:
        ref_nodes, t_ref = nodes_of(ref_levels, sampler, mode)
        src_nodes_own, t_src = nodes_of(src_levels, sampler, mode)
        ref_nodes, src_nodes = ref_nodes.astype(np.float64), to_ref(src_nodes_own)
        d_s2r, nn_s2r = nearest(ref_nodes, src_nodes)
        d_r2s, nn_r2s = nearest(src_nodes, ref_nodes)
        src_in = ref_tree0.query(src_nodes, distance_upper_bound=args.overlap_radius)[0] <= args.overlap_radius
        ref_in = src_tree0.query(ref_nodes, distance_upper_bound=args.overlap_radius)[0] <= args.overlap_radius
        s_rep, r_rep = d_s2r <= args.radius, d_r2s <= args.radius
        in_overlap = np.concatenate([s_rep[src_in], r_rep[ref_in]])
        mutual = (nn_r2s[nn_s2r] == np.arange(len(src_nodes))) & s_rep
        pairs = np.stack([nn_s2r[mutual], np.flatnonzero(mutual)], axis=1)
        overlaps = patch_overlaps(ref_f, src_f, ref_nodes, src_nodes, pairs, args.patch_radius)
        out[mode] = {
            "nodes": 0.5 * (len(ref_nodes) + len(src_nodes)),
            "rep s->r": s_rep.mean(),
            "rep r->s": r_rep.mean(),
            "rep ovl": in_overlap.mean() if len(in_overlap) else np.nan,
            "pairs": float(len(pairs)),
            "patch ovl": overlaps.mean() if len(overlaps) else np.nan,
            "ms/cloud": 500.0 * (t_ref + t_src),
        }
    return out


def run_benchmark(name: str, data: Path, args: argparse.Namespace) -> None:
    cfg = get_config("3dmatch")
    metadata = load_pickle(data / "metadata" / f"{name}.pkl")[: args.limit]
    cache: dict[str, list[np.ndarray]] = {}

    def levels(rel: str) -> list[np.ndarray]:
        if rel not in cache:
            cache[rel] = build_levels(read_points(data / "data" / rel), cfg.pyramid.num_stages,
                                      cfg.pyramid.init_voxel_size)
        return cache[rel]

    results = [
        evaluate_pair(levels(m["pcd0"]), levels(m["pcd1"]), np.asarray(m["rotation"], np.float64),
                      np.asarray(m["translation"], np.float64), cfg.sampler, args)
        for m in metadata
    ]
    columns = list(results[0][MODES[0]])
    print(f"\n{name}: {len(results)} pairs (mean over pairs)")
    print(f"| {'nodes type':<11}| " + " | ".join(f"{c:>9}" for c in columns) + " |")
    print("|" + "-" * 12 + "|" + "|".join("-" * 11 for _ in columns) + "|")
    for mode in MODES:
        values = [np.nanmean([r[mode][c] for r in results]) for c in columns]
        cells = [f"{v:9.1f}" if c in ("nodes", "pairs", "ms/cloud") else f"{v:9.3f}" for c, v in zip(columns, values)]
        print(f"| {mode:<11}| " + " | ".join(cells) + " |")
    for mode in MODES:
        missing = sum(np.isnan(r[mode]["patch ovl"]) for r in results)
        if missing:
            print(f"  {mode}: {missing} pair(s) without any GT-matched node pair (left out of 'patch ovl')")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the 3dmatch_mini folder")
    parser.add_argument("--benchmarks", nargs="+", default=["3DMatch", "3DLoMatch"])
    parser.add_argument("--radius", type=float, default=0.1, help="node repeatability / matching radius (m)")
    parser.add_argument("--overlap-radius", type=float, default=0.05, help="node-in-overlap radius (m)")
    parser.add_argument("--patch-radius", type=float, default=0.05, help="patch point partner radius (m)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N pairs of each benchmark")
    args = parser.parse_args()
    if not (args.data / "metadata").is_dir():
        raise SystemExit(f"{args.data}: no 3dmatch_mini data here (pass --data)")
    for name in args.benchmarks:
        run_benchmark(name, args.data, args)


if __name__ == "__main__":
    main()
