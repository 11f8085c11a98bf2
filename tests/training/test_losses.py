"""Circle loss, point-matching loss and their sum against ``losses.json`` and ``units.npz`` group (f).

Tolerances: losses rtol 1e-5 (README §4, "losses given the stored output dict"); circle-loss gradients rtol 1e-4
with atol 1e-7 (autograd through logsumexp/softplus in float32; the largest gradient entry is ~1e-2, so 1e-7
absorbs float32 round-off on near-zero entries). On the public cases all of them match bit for bit.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hybridpoint.config import LossConfig, from_reference_config
from hybridpoint.model.stages import PairOutput
from hybridpoint.training.losses import (
    coarse_matching_loss,
    fine_matching_loss,
    registration_loss,
    weighted_circle_loss,
)
from tests.conftest import UNITS_CASES, Case
from tests.parity_tolerances import TOLERANCES

LOSS, GRAD = TOLERANCES["losses"], TOLERANCES["loss_gradients"]

_OUTPUT_KEYS = (
    "ref_feats_c", "src_feats_c", "gt_node_corr_indices", "gt_node_corr_overlaps",
    "ref_node_corr_knn_points", "src_node_corr_knn_points", "ref_node_corr_knn_masks", "src_node_corr_knn_masks",
    "matching_scores",
)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a))


def _loss_cfg(case: Case) -> LossConfig:
    return from_reference_config(case.config).loss


def _units(case: Case):
    return case.npz("units")


def test_registration_loss_matches_losses_json(case: Case) -> None:
    output = {key: _t(case.get("model_train", key)) for key in _OUTPUT_KEYS}
    assert output["matching_scores"].shape[0] == 128  # the sampled GT patches, not the eval predictions
    losses = registration_loss(PairOutput.from_reference_dict(output), _t(case.npz("input")["transform"]),
                               _loss_cfg(case))
    expected = json.loads((case.root / "losses.json").read_text())
    for key in ("coarse_loss", "fine_loss", "loss"):
        np.testing.assert_allclose(losses[key].item(), expected[key], rtol=LOSS.rtol, err_msg=key)


@pytest.mark.parametrize("case", UNITS_CASES, indirect=True)
def test_circle_loss_and_gradients(case: Case) -> None:
    u = _units(case)
    ref = _t(u["circle_ref_feats"]).requires_grad_()
    src = _t(u["circle_src_feats"]).requires_grad_()
    loss = coarse_matching_loss(
        ref, src, _t(u["circle_gt_node_corr_indices"]), _t(u["circle_gt_node_corr_overlaps"]), _loss_cfg(case)
    )
    loss.backward()
    np.testing.assert_allclose(loss.item(), float(u["circle_loss"]), rtol=LOSS.rtol)
    np.testing.assert_allclose(ref.grad.numpy(), u["circle_grad_ref_feats"], rtol=GRAD.rtol, atol=GRAD.atol)
    np.testing.assert_allclose(src.grad.numpy(), u["circle_grad_src_feats"], rtol=GRAD.rtol, atol=GRAD.atol)


@pytest.mark.parametrize("case", UNITS_CASES, indirect=True)
def test_fine_loss_unit(case: Case) -> None:
    u = _units(case)
    args = [_t(u[f"fineloss_{k}"]) for k in
            ("ref_knn_points", "src_knn_points", "ref_knn_masks", "src_knn_masks", "matching_scores", "transform")]
    loss = fine_matching_loss(*args, _loss_cfg(case).positive_radius)
    np.testing.assert_allclose(loss.item(), float(u["fineloss_loss"]), rtol=LOSS.rtol)


# ------------------------------------------------------------------------------------------ hand-made cases


def test_weighted_circle_loss_hand_computed() -> None:
    """2x3 problem, float64 NumPy transcription of the formula. Rows 0 and 1 and columns 0 and 1 have a
    positive and a negative; column 2 has no positive and is excluded. As in the reference, every entry of a
    row/column enters the logsumexp, non-positive (non-negative) entries with weight 0, i.e. as exp(0) = 1."""
    d = torch.tensor([[0.5, 1.0, 1.2], [0.3, 0.4, 1.3]])
    pos = torch.tensor([[True, False, False], [False, True, False]])
    neg = torch.tensor([[False, True, True], [True, False, True]])
    pm, nm, po, no, s = 0.1, 1.4, 0.1, 1.4, 24.0
    loss = weighted_circle_loss(pos, neg, d, pm, nm, po, no, s)

    dn, pn, nn = d.double().numpy(), pos.numpy(), neg.numpy()
    pos_logits = s * (dn - pm) * np.where(pn, np.maximum(dn - po, 0), 0)
    neg_logits = s * (nm - dn) * np.where(nn, np.maximum(no - dn, 0), 0)

    def term(axis: int) -> np.ndarray:
        lse = np.log(np.exp(pos_logits).sum(axis)) + np.log(np.exp(neg_logits).sum(axis))
        return np.log1p(np.exp(lse)) / s

    expected = (term(1).mean() + term(0)[:2].mean()) / 2
    np.testing.assert_allclose(loss.item(), expected, rtol=1e-6)
    # Dropping the only negative of row 1 and column 0 removes them from the means.
    neg2 = neg.clone()
    neg2[1, 0] = False
    assert not torch.isclose(weighted_circle_loss(pos, neg2, d, pm, nm, po, no, s), loss)


def test_coarse_loss_mid_overlaps_are_neither_class() -> None:
    """Pairs with 0 < overlap <= positive_overlap are neither positive nor negative, so their overlap value
    does not matter; just above the threshold the pair becomes a weighted positive and the loss changes."""
    cfg = LossConfig()
    gen = torch.Generator().manual_seed(0)
    ref = torch.nn.functional.normalize(torch.randn(5, 8, generator=gen), dim=1)
    src = torch.nn.functional.normalize(torch.randn(4, 8, generator=gen), dim=1)
    idx = torch.tensor([[0, 0], [1, 1], [2, 2]])

    def loss(mid: float) -> torch.Tensor:
        return coarse_matching_loss(ref, src, idx, torch.tensor([0.6, mid, 0.3]), cfg)

    assert torch.equal(loss(0.05), loss(0.1))
    assert not torch.isclose(loss(0.05), loss(0.11))


def test_fine_loss_hand_computed() -> None:
    """One 2x2 patch pair, identity GT: ref 0 <-> src 0 match; ref 1 and src 1 are valid but unmatched
    (dustbin labels); loss = -mean(S[0,0], S[1,2], S[2,1])."""
    ref = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]])
    src = torch.tensor([[[0.01, 0, 0], [0, 1, 0]]])
    masks = torch.tensor([[True, True]])
    scores = torch.arange(9, dtype=torch.float32).reshape(1, 3, 3) * -0.1
    loss = fine_matching_loss(ref, src, masks, masks, scores, torch.eye(4), 0.05)
    np.testing.assert_allclose(loss.item(), -(0.0 - 0.5 - 0.7) / 3, rtol=1e-6)
    # A masked src point gets no dustbin label: only S[0,0] and S[1,2] remain.
    loss = fine_matching_loss(ref, src, masks, torch.tensor([[True, False]]), scores, torch.eye(4), 0.05)
    np.testing.assert_allclose(loss.item(), -(0.0 - 0.5) / 2, rtol=1e-6)
    # A pair exactly at the radius (0.5, exact in float32) is not a match: both points go to the dustbin.
    far = torch.tensor([[[0.5, 0, 0], [0, 1, 0]]])
    loss = fine_matching_loss(ref, far, masks, masks, scores, torch.eye(4), 0.5)
    np.testing.assert_allclose(loss.item(), -(-0.2 - 0.5 - 0.6 - 0.7) / 4, rtol=1e-6)


@pytest.mark.parametrize("weights", [(1.0, 1.0), (0.5, 2.0)])
def test_registration_loss_weights(weights: tuple[float, float]) -> None:
    cfg = LossConfig(weight_coarse_loss=weights[0], weight_fine_loss=weights[1])
    gen = torch.Generator().manual_seed(3)
    out = {
        "ref_feats_c": torch.nn.functional.normalize(torch.randn(3, 4, generator=gen), dim=1),
        "src_feats_c": torch.nn.functional.normalize(torch.randn(3, 4, generator=gen), dim=1),
        "gt_node_corr_indices": torch.tensor([[0, 0], [1, 1]]),
        "gt_node_corr_overlaps": torch.tensor([0.5, 0.4]),
        "ref_node_corr_knn_points": torch.zeros(1, 2, 3),
        "src_node_corr_knn_points": torch.zeros(1, 2, 3),
        "ref_node_corr_knn_masks": torch.ones(1, 2, dtype=torch.bool),
        "src_node_corr_knn_masks": torch.ones(1, 2, dtype=torch.bool),
        "matching_scores": -torch.rand(1, 3, 3, generator=gen),
    }
    losses = registration_loss(PairOutput.from_reference_dict(out), torch.eye(4), cfg)
    expected = weights[0] * losses["coarse_loss"] + weights[1] * losses["fine_loss"]
    torch.testing.assert_close(losses["loss"], expected)
