"""End to end from raw points with our own preprocessing, against the reference's final outputs.

On generic (non-lattice) inputs the result must be the reference's: same nodes in the same order, same node
and dense correspondences, transform within 0.05° / 1 mm. The demo pair lies on a 6 mm lattice where the
reference itself moves (parity README, last section: 99.5-100 % node sets, 91-100 % dense correspondences,
up to 1.3° / 47 mm under a mere shuffle); there we ask for exact nodes and for no more spread than that.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import hybridpoint
from hybridpoint.registration.metrics import relative_rotation_error, relative_translation_error
from tests.conftest import Case, model_for


def _rows(a: np.ndarray, b: np.ndarray) -> set:
    return set(map(tuple, np.hstack([a, b]).astype(np.float32).tolist()))


@pytest.mark.parametrize("name", ["hybridpoint_kitti_small", "geotransformer_3dmatch_small", "hybridpoint_3dmatch"])
def test_register_from_raw_points(name):
    case = Case(name)
    torch.set_num_threads(2)
    inp, ev = case.npz("input"), case.npz("model_eval")
    result = hybridpoint.register(inp["src_points"], inp["ref_points"], model_for(case), voxelize=False, refine=None)
    np.testing.assert_array_equal(result.ref_nodes.astype(np.float32), ev["ref_points_c"])
    np.testing.assert_array_equal(result.src_nodes.astype(np.float32), ev["src_points_c"])
    if name.startswith("hybridpoint"):
        expected_salient = (int(case.get("preprocess", "ref_length_iss")), int(case.get("preprocess", "src_length_iss")))
    else:
        expected_salient = (0, 0)  # GeoTransformer: superpoint nodes
    assert result.num_salient == expected_salient
    ours_nodes = set(map(tuple, result.node_corr.tolist()))
    ref_nodes = set(zip(ev["ref_node_corr_indices"].tolist(), ev["src_node_corr_indices"].tolist()))
    ours = _rows(result.ref_corr_points, result.src_corr_points)
    ref = _rows(ev["ref_corr_points"], ev["src_corr_points"])
    rre = relative_rotation_error(ev["estimated_transform"][:3, :3].astype(np.float64), result.transform[:3, :3])
    rte = relative_translation_error(ev["estimated_transform"][:3, 3].astype(np.float64), result.transform[:3, 3])
    if "3dmatch" in name:  # the demo pair is lattice data: allow the reference's own spread
        # Random weights make the coarse scores nearly flat (README §5: gaps down to 5e-7 relative), so a
        # 1e-5 feature difference can swap a few pairs across the budget cut: nodes are exact, pairs ≥ 99 %.
        assert len(ours_nodes & ref_nodes) >= 0.99 * len(ref_nodes)
        assert len(ours & ref) >= 0.91 * len(ref)
        assert rre <= 1.3 and rte <= 0.047
    else:
        assert ours_nodes == ref_nodes
        assert ours == ref
        assert rre <= 0.05 and rte <= 1e-3
    # Random test weights: the success verdict (calibrated for trained models) is not part of the parity check.
