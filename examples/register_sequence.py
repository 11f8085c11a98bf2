"""Register a sequence of scans into one map (pairwise odometry with HybridPoint).

Each scan is registered onto the previous one; chaining the relative transforms gives the pose of every scan in
the frame of the first (pose_k = pose_{k-1} @ T_{k-1,k}). All scans are moved into that frame, fused and
grid-subsampled into one map. A pair that fails (``success`` False or fitness below ``--min-fitness``) is
reported on stderr and keeps the identity relative motion.

Usage:
    python examples/register_sequence.py scan0.ply scan1.ply scan2.ply --weights model.safetensors \\
        [--config 3dmatch] [--voxel 0.05] [--output map.ply] [--poses poses.log] [--poses poses.txt]

Outputs: the map (.ply or any format of ``hybridpoint.data.io.write_points``); the poses as a 3DMatch ``.log``
(block ``0 k n`` + the 4x4 mapping scan k into scan 0) and/or a ``.txt`` (one 4x4 per scan, ``#`` comments).
Results go to stdout (one line per scan), logs to stderr; a bad file exits with code 2 and a one-line error.
"""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from itertools import accumulate
from pathlib import Path

import numpy as np

import hybridpoint
from hybridpoint.data import io
from hybridpoint.data.grid import grid_subsample
from hybridpoint.evaluation.logs import LogEntry, write_log

log = logging.getLogger("register_sequence")


def chain_poses(relative_transforms: list[np.ndarray]) -> list[np.ndarray]:
    """Poses in the first scan's frame from the (4, 4) T_{k-1,k} (scan k into k-1): n-1 transforms → n poses."""
    return list(accumulate((np.asarray(T, dtype=np.float64) for T in relative_transforms), np.matmul,
                           initial=np.eye(4)))


def fuse(scans: list[np.ndarray], poses: list[np.ndarray], voxel: float) -> np.ndarray:
    """(M, 3) float64 map: every (N_k, 3) scan mapped by its pose, stacked and grid-subsampled at ``voxel``."""
    points = np.concatenate([hybridpoint.apply_transform(s, T) for s, T in zip(scans, poses)])
    # grid_subsample works in float32: shift by a whole number of voxels first (same cells, no precision loss).
    offset = np.round(points.mean(axis=0) / voxel) * voxel
    down, _ = grid_subsample(points - offset, np.array([len(points)]), voxel)
    return down.astype(np.float64) + offset


def write_poses(path: Path, poses: list[np.ndarray], names: list[str]) -> None:
    """``.log``: 3DMatch trajectory (``0 k n`` headers); ``.txt``: the 4x4s stacked, one ``#`` line per scan."""
    if path.suffix.lower() == ".log":
        write_log(path, [LogEntry(0, k, len(poses), T) for k, T in enumerate(poses)])
        return
    with io.atomic_write(path, "w") as f:
        for k, (T, name) in enumerate(zip(poses, names)):
            np.savetxt(f, T, fmt="%.10f", header=f"scan {k}: {name} (maps scan {k} into scan 0)")


def positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def parse_args(argv: list[str] | None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scans", nargs="+", type=Path, metavar="SCAN", help="point clouds, in sequence order")
    p.add_argument("--weights", "-w", type=Path, required=True, help="checkpoint (.safetensors or official .pth.tar)")
    p.add_argument("--config", "-c", help="preset name or config.json (default: the checkpoint's own)")
    p.add_argument("--device", help="cpu, cuda, ... (default: CUDA when available)")
    p.add_argument("--voxel", type=positive, default=0.05, help="map grid size, in scan units (default 0.05)")
    p.add_argument("--min-fitness", type=float, default=0.05, help="below this a pair counts as failed (0.05)")
    p.add_argument("--output", "-o", type=Path, default=Path("map.ply"), help="fused map (default map.ply)")
    p.add_argument("--poses", type=Path, action="append",
                   help="poses file, .log (3DMatch) or .txt; repeat for both (default poses.log)")
    args = p.parse_args(argv)
    args.poses = args.poses or [Path("poses.log")]
    if args.output.suffix.lower() not in io.POINT_WRITE_FORMATS:
        p.error(f"--output {args.output}: unknown point-cloud extension (use {', '.join(io.POINT_WRITE_FORMATS)})")
    for path in args.poses:
        if path.suffix.lower() not in (".log", ".txt"):
            p.error(f"--poses {path}: unknown extension (use .log or .txt)")
    return p, args


def relative_motion(k: int, src: np.ndarray, ref: np.ndarray, model, args: argparse.Namespace
                    ) -> tuple[np.ndarray, bool]:
    """(T_{k-1,k} (4, 4), True), or (identity, False) with a message on stderr when the registration fails."""
    try:
        result = hybridpoint.register(src, ref, model)
    except hybridpoint.RegistrationError as exc:
        problem = str(exc)
    else:
        if result.success and result.fitness >= args.min_fitness:
            log.info("scan %d onto %d: fitness %.3f", k, k - 1, result.fitness)
            return result.transform, True
        problem = result.message or f"fitness {result.fitness:.3f} < --min-fitness {args.min_fitness}"
    log.warning("scan %d onto %d: registration failed (%s); keeping the identity relative motion", k, k - 1, problem)
    return np.eye(4), False


def main(argv: list[str] | None = None) -> int:
    """Run the script; returns the exit code (bad files / options: a one-line error and SystemExit(2))."""
    parser, args = parse_args(argv)
    try:
        scans = [io.as_points(path) for path in args.scans]  # every file checked before any slow work
        model = hybridpoint.load_model(weights=args.weights, config=args.config, device=args.device)
        pairs = [relative_motion(k, scans[k], scans[k - 1], model, args) for k in range(1, len(scans))]
        poses = chain_poses([T for T, _ in pairs])
        fused = fuse(scans, poses, args.voxel)
        io.write_points(args.output, fused)
        for path in args.poses:
            write_poses(path, poses, [str(s) for s in args.scans])
    except hybridpoint.HybridPointError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    for k, (path, pose, ok) in enumerate(zip(args.scans, poses, [True] + [ok for _, ok in pairs])):
        status = "ok" if ok else "failed (identity)"
        print(f"{k}\t{path}\t{status}\tposition " + " ".join(f"{x:.4f}" for x in pose[:3, 3]))
    log.info("map: %s (%d points); poses: %s", args.output, len(fused), ", ".join(map(str, args.poses)))
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    warnings.showwarning = lambda msg, *a, **k: print(f"warning: {msg}", file=sys.stderr)  # one line each
    sys.exit(main())
