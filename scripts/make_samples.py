"""Regenerate the bundled sample pairs in ``samples/`` (synthetic, seed 7; not in any training or held-out set).

``room_*``: an indoor RGB-D pair (2.5 cm grid); ``street_*``: a 64-beam LiDAR pair about 6 m apart (0.3 m grid).
Each pair has ``*_gt.txt``: the 4x4 transform that maps src into ref.

Usage: python scripts/make_samples.py [--only street]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hybridpoint.data.io import write_points, write_transform
from hybridpoint.data.synthetic import OutdoorConfig
from hybridpoint.data.synthetic.indoor import make_indoor_pair
from hybridpoint.data.synthetic.outdoor import make_outdoor_pair

SAMPLES = Path(__file__).resolve().parents[1] / "samples"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=["room", "street"], default=None)
    args = p.parse_args()
    pairs = {
        "room": lambda: make_indoor_pair((7, 0), (0.3, 1.0)),
        "street": lambda: make_outdoor_pair((7, 0), OutdoorConfig(pair_distance=(5.5, 6.5))),
    }
    for name, make in pairs.items():
        if args.only not in (None, name):
            continue
        pair = make()
        write_points(SAMPLES / f"{name}_ref.ply", pair.ref_points, dtype=np.float32)
        write_points(SAMPLES / f"{name}_src.ply", pair.src_points, dtype=np.float32)
        write_transform(SAMPLES / f"{name}_gt.txt", pair.transform)
        print(f"{name}: {len(pair.ref_points)} + {len(pair.src_points)} points, overlap {pair.overlap:.2f}")


if __name__ == "__main__":
    main()
