"""Time :func:`ransac_registration` (RANSAC-1k, the paper's "pose2") on synthetic correspondences.

    .venv/bin/python benchmarks/bench_ransac.py [--correspondences 5000] [--iterations 1000] [--device cpu]

Prints the median wall time per call over ``--repeats`` calls (after one warm-up call).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from hybridpoint.registration.ransac import ransac_registration


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--correspondences", type=int, default=5000)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--outlier-ratio", type=float, default=0.9)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--device", default="cpu", help="cpu, or cuda: tensors in, tensors out")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    rng = np.random.default_rng(0)
    n = args.correspondences
    src = rng.uniform(-2, 2, size=(n, 3))
    R = Rotation.random(random_state=0).as_matrix()
    ref = src @ R.T + [0.5, -0.2, 1.0] + rng.normal(0, 0.01, size=(n, 3))
    outliers = rng.random(n) < args.outlier_ratio
    ref[outliers] = rng.uniform(-3, 3, size=(outliers.sum(), 3))
    if args.device != "cpu":
        ref, src = (torch.from_numpy(x).to(args.device) for x in (ref, src))

    def call():
        transform, _ = ransac_registration(ref, src, 0.05, num_iterations=args.iterations, seed=0)
        if isinstance(transform, torch.Tensor) and transform.is_cuda:
            torch.cuda.synchronize()

    call()
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    print(
        f"ransac_registration: {n} correspondences, {args.iterations} iterations, device {args.device}, "
        f"{torch.get_num_threads()} threads: median {1000 * statistics.median(times):.1f} ms/call "
        f"(min {1000 * min(times):.1f}, max {1000 * max(times):.1f}, {args.repeats} calls)"
    )


if __name__ == "__main__":
    main()
