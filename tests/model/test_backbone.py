"""The backbone's reference cache: a rotation search's later passes run the source's rows only."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridpoint.data.pyramid import build_pyramid
from hybridpoint.model.backbone import ReferenceCache
from hybridpoint.model.checkpoint import create_model
from hybridpoint.registration.rotation_search import rotate_source
from tests.helpers import room_pair, tiny_config


@pytest.fixture(scope="module", params=[{}, {"local_frames": True, "shape_features": True}],
                ids=["plain", "invariant"])
def model_and_batch(request):
    cfg = tiny_config().replace(backbone=request.param)
    model = create_model(cfg, seed=0).eval()
    src, ref, _ = room_pair(0)
    batch = build_pyramid([ref.astype(np.float32), src.astype(np.float32)], cfg, full_upsampling=False).to_torch()
    return model, batch


def _backbone(model, batch, reference=None):
    inputs = (batch["features"], batch["points"], batch["neighbors"], batch["subsampling"], batch["upsampling"])
    with torch.no_grad():
        if reference is None:
            return model.backbone(*inputs, batch["lengths"])
        return model.backbone.forward_with_reference(*inputs, [int(n[0]) for n in batch["lengths"]], reference)


def test_the_recording_pass_is_the_plain_pass(model_and_batch):
    model, batch = model_and_batch
    cache = ReferenceCache()
    recorded = _backbone(model, batch, cache)
    for ours, plain, n in zip(recorded, _backbone(model, batch), [int(n[0]) for n in batch["lengths"][1:]]):
        assert torch.equal(ours, plain)
    assert [len(f) for f in cache.features] == [int(n[0]) for n in batch["lengths"][1:]]


def test_replaying_the_same_source_reproduces_the_whole_batch(model_and_batch):
    """The source's rows alone, normalised with the recorded reference share, give the batch's features."""
    model, batch = model_and_batch
    cache = ReferenceCache()
    plain = _backbone(model, batch, cache)
    replayed = _backbone(model, batch, cache)
    for ours, whole in zip(replayed, plain):
        torch.testing.assert_close(ours, whole, rtol=1e-4, atol=1e-4)


def test_a_turned_source_keeps_the_recorded_reference_rows(model_and_batch):
    model, batch = model_and_batch
    cache = ReferenceCache()
    first = _backbone(model, batch, cache)
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = rotate_source(batch, R, np.zeros(3))
    again = _backbone(model, turned, cache)
    full = _backbone(model, turned)
    for level, (a, f, n) in enumerate(zip(again, first, [int(n[0]) for n in batch["lengths"][1:]])):
        assert torch.equal(a[:n], f[:n])  # the reference's rows: the first pass's
        assert a.shape == full[level].shape and torch.isfinite(a).all()


def test_a_cache_serves_one_pair(model_and_batch):
    model, _ = model_and_batch
    cfg = model.cfg
    clouds = [c.astype(np.float32) for pair in (room_pair(0), room_pair(1)) for c in pair[1::-1]]
    batch = build_pyramid(clouds, cfg).to_torch()
    with torch.no_grad(), pytest.raises(ValueError, match="one"):
        model(batch, reference=ReferenceCache())


def test_the_cache_keeps_what_a_rigid_move_of_the_source_leaves_unchanged(model_and_batch, monkeypatch):
    """Later passes reuse the first pass's partition and geometric embeddings (embedded once), with the turned
    source's own patch coordinates; a rigid move changes the embeddings only by round-off."""
    model, batch = model_and_batch
    calls = []
    real_embed = type(model.transformer).embed

    def counting(self, *args):
        calls.append(1)
        return real_embed(self, *args)

    monkeypatch.setattr(type(model.transformer), "embed", counting)
    cache = ReferenceCache()
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    turned = rotate_source(batch, R, np.array([0.3, -0.2, 0.1]))
    with torch.no_grad():
        model(batch, reference=cache)
        out = model(turned, reference=cache)[0]
        fresh = model(turned)[0]
    assert len(calls) == 2  # the recording pass and the plain one; not the cached pass
    assert torch.equal(out.patches.src_knn_indices, cache.patches.src_knn_indices)
    src_f = torch.cat([out.nodes.src_points_f, out.nodes.src_points_f.new_zeros((1, 3))])
    torch.testing.assert_close(out.patches.src_knn_points, src_f[out.patches.src_knn_indices])  # turned coordinates
    ref_embed, src_embed = model.transformer.embed(fresh.nodes.ref_points_c[None], fresh.nodes.src_points_c[None])
    torch.testing.assert_close(cache.embeddings[0], ref_embed)
    # The source's: equal to round-off but for the few entries whose k nearest anchors are a near-tie (a rigid
    # move can swap two equidistant anchors; either choice is the reference's computation).
    close = torch.isclose(cache.embeddings[1], src_embed, rtol=1e-4, atol=1e-4)
    assert close.float().mean() > 0.999


@pytest.mark.parametrize("shape_features", [False, True])
def test_local_frames_make_the_features_independent_of_the_source_orientation(shape_features):
    cfg = tiny_config().replace(backbone={"local_frames": True, "shape_features": shape_features})
    model = create_model(cfg, seed=0).eval()
    src, ref, _ = room_pair(0)
    batch = build_pyramid([ref.astype(np.float32), src.astype(np.float32)], cfg, full_upsampling=False).to_torch()
    R = np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]])  # 0.96 rad about a tilted axis
    turned = rotate_source(batch, R, np.asarray(src.mean(axis=0)))
    for level, (a, b) in enumerate(zip(_backbone(model, batch), _backbone(model, turned))):
        err = ((a - b).norm(dim=1) / a.norm(dim=1).clamp(min=1e-6)).median()
        assert err < 1e-3, (level, float(err))
    plain = create_model(tiny_config(), seed=0).eval()
    a, b = _backbone(plain, batch)[0], _backbone(plain, turned)[0]
    assert ((a - b).norm(dim=1) / a.norm(dim=1).clamp(min=1e-6)).median() > 1e-2  # a rigid kernel is not


def test_shape_features_widen_the_first_kpconv_and_change_its_input():
    cfg = tiny_config().replace(backbone={"local_frames": True, "shape_features": True})
    model = create_model(cfg, seed=0).eval()
    plain = create_model(tiny_config().replace(backbone={"local_frames": True}), seed=0).eval()
    assert model.backbone.encoder1_1.KPConv.weights.shape[1] == cfg.backbone.input_dim + 3
    with torch.no_grad():  # the same weights on the ones channel and zeros on the shape channels: the same features
        for (name, mine), theirs in zip(model.state_dict().items(), plain.state_dict().values()):
            if mine.shape == theirs.shape:
                mine.copy_(theirs)
            else:
                mine.zero_()[:, :theirs.shape[1]] = theirs
    src, ref, _ = room_pair(0)
    batch = build_pyramid([ref.astype(np.float32), src.astype(np.float32)], cfg, full_upsampling=False).to_torch()
    torch.testing.assert_close(_backbone(model, batch)[0], _backbone(plain, batch)[0])
    with torch.no_grad():
        model.backbone.encoder1_1.KPConv.weights[:, 1:] = 1.0
    assert not torch.allclose(_backbone(model, batch)[0], _backbone(plain, batch)[0])
