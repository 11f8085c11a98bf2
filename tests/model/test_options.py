"""Options beyond the reference and the ablation switches of the paper's Tables 2 and 3, on synthetic node
sets (no reference vectors needed)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridpoint.config import get_config
from hybridpoint.data.pyramid import build_pyramid
from hybridpoint.model.checkpoint import create_model, load_checkpoint, save_checkpoint
from hybridpoint.model.matching import dual_classes_matching
from hybridpoint.training.losses import registration_loss
from tests.helpers import random_transform, room_cloud, room_pair, tiny_config


def _coarse_inputs(seed: int = 0):
    """Nodes of a room (ref: 140, the first 60 salient; src: 130, the first 55 salient) where 70 % of the src
    nodes are moved ref nodes (5 mm noise) of the same class with noisy copies of their features, the rest
    random; 32-dim unit features; a few empty (masked) nodes. Returns dual_classes_matching's inputs."""
    rng = np.random.default_rng(seed)
    room = room_cloud(seed)
    ref_pts = room[rng.choice(len(room), 140, replace=False)]
    n_src, rs, ss = 130, 60, 55
    ref_f = rng.normal(size=(140, 32))
    match = np.concatenate([rng.choice(rs, ss, replace=False), rs + rng.choice(140 - rs, n_src - ss, replace=False)])
    true = rng.random(n_src) < 0.7
    T = random_transform(seed + 1)
    src_pts = np.where(true[:, None], (ref_pts[match] - T[:3, 3]) @ T[:3, :3], rng.uniform(0, 3, (n_src, 3)))
    src_pts = src_pts + rng.normal(scale=0.005, size=src_pts.shape)
    noisy = ref_f[match] + rng.normal(scale=0.5, size=(n_src, 32))
    src_f = np.where(true[:, None], noisy, rng.normal(size=(n_src, 32)))
    unit = lambda f: torch.nn.functional.normalize(torch.from_numpy(f).float(), dim=1)  # noqa: E731
    ref_m, src_m = torch.ones(140, dtype=torch.bool), torch.ones(n_src, dtype=torch.bool)
    ref_m[[5, 100]] = False
    src_m[[7]] = False
    return (unit(ref_f), unit(src_f), torch.from_numpy(ref_pts).float(), torch.from_numpy(src_pts).float(), ref_m,
            src_m, rs, ss)


@pytest.mark.parametrize("spectral", ["none", "salient", "nonsalient", "both"])
def test_spectral_branches(spectral):
    args = _coarse_inputs()
    cfg = get_config("3dmatch", coarse={"spectral": spectral}).coarse
    m = dual_classes_matching(*args, cfg)
    iss, sup = m.debug["iss_select"], m.debug["sup_select"]
    n_sal = m.num_salient_pairs
    n_non = len(m.ref_indices) - n_sal
    assert n_sal == (int(0.1 * iss) if spectral in ("salient", "both") else iss)
    assert n_non == (int(0.1 * sup) if spectral in ("nonsalient", "both") else sup)
    assert bool((m.ref_indices[:n_sal] < args[6]).all()) and bool((m.ref_indices[n_sal:] >= args[6]).all())


def test_single_topk_without_dual_matching():
    args = _coarse_inputs()
    cfg = get_config("3dmatch-hybrid-nodm").coarse
    m = dual_classes_matching(*args, cfg)
    assert len(m.ref_indices) == cfg.num_correspondences and m.num_salient_pairs == 0


def test_scale_aware_threshold_changes_spectral_matching():
    args = _coarse_inputs()
    cfg = get_config("3dmatch").coarse
    default = dual_classes_matching(*args, cfg)
    wide = dual_classes_matching(*args, cfg, sm_threshold=0.5)
    kept = lambda m: set(zip(m.ref_indices[m.num_salient_pairs:].tolist(), m.src_indices[m.num_salient_pairs:].tolist()))  # noqa: E731
    assert len(kept(default)) == len(kept(wide))  # the top-10 % budget is the same
    assert kept(default) != kept(wide)


def test_separate_cost_matrices_train_and_roundtrip(tmp_path):
    cfg = tiny_config().replace(fine={"separate_cost_matrices": True})
    model = create_model(cfg, seed=0)
    assert {"fine_heads.salient.weight", "fine_heads.nonsalient.weight"} <= set(model.state_dict())
    src, ref, T = room_pair(0)
    batch = build_pyramid([ref.astype(np.float32), src.astype(np.float32)], cfg).to_torch()
    model.train()
    out = model(batch, transforms=[torch.from_numpy(T).float()], rng=np.random.default_rng(0))[0]
    loss = registration_loss(out, torch.from_numpy(T).float(), cfg.loss)["loss"]
    loss.backward()
    assert torch.isfinite(loss)
    assert model.fine_heads["salient"].weight.grad is not None or model.fine_heads["nonsalient"].weight.grad is not None
    path = save_checkpoint(model, tmp_path / "m.safetensors")
    again = load_checkpoint(path)
    assert again.cfg.fine.separate_cost_matrices
    for key, value in model.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key
