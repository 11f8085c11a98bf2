"""Typed stage outputs: the model's PairOutput and the reference's flat dict convert both ways."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridpoint.data.pyramid import build_pyramid
from hybridpoint.model.checkpoint import create_model
from hybridpoint.model.stages import PairOutput
from tests.helpers import room_pair, tiny_config


@pytest.fixture(scope="module")
def outputs():
    cfg = tiny_config()
    model = create_model(cfg, seed=0).eval()
    src, ref, T = room_pair(0)
    batch = build_pyramid([ref.astype(np.float32), src.astype(np.float32)], cfg).to_torch()
    with torch.no_grad():
        return model(batch, transforms=[torch.from_numpy(T).float()])[0], T


def test_stages_are_filled_in_inference(outputs):
    out, _ = outputs
    n, c, r = out.nodes, out.node_corr, out.registration
    assert n.ref_points_c.shape[1] == 3 and 0 <= n.ref_num_salient <= len(n.ref_points_c)
    assert out.features.ref_feats_c.shape == (len(n.ref_points_c), out.features.ref_feats_c.shape[1])
    assert torch.equal(c.patch_ref, c.ref_indices)  # inference: the predicted pairs are matched
    assert c.gt_indices is not None and c.sampled_overlaps is None
    assert r.transform.shape == (4, 4) and len(r.ref_corr_points) == len(r.corr_scores)
    if out.point_matches is not None:
        assert out.point_matches.matching_scores.shape[0] == len(c.patch_ref)


def test_reference_dict_round_trip(outputs):
    out, _ = outputs
    ref = out.to_reference_dict()
    for key in ("ref_points_c", "ref_length_iss", "gt_node_corr_indices", "ref_node_corr_indices",
                "estimated_transform", "transformer_ref_feats_out"):
        assert key in ref
    again = PairOutput.from_reference_dict(ref).to_reference_dict()
    assert list(again) == list(ref)
    assert all(again[k] is ref[k] for k in ref)
    with pytest.raises(KeyError):
        PairOutput.from_reference_dict({"no_such_key": 1})
