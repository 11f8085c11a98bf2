"""KPConv and GroupNorm against direct, unoptimised formulas (the reference's)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridpoint.model.kpconv import GroupNorm, KPConv, NormSplit, local_shape, norm_split, query_normals
from tests.helpers import random_transform


@pytest.mark.parametrize("offset", [0.0, 50.0])
def test_group_norm_equals_torch_on_the_transpose(offset):
    torch.manual_seed(0)
    x = (torch.randn(3000, 64) * 2.0 + offset).double().requires_grad_()
    norm = GroupNorm(8, 64).double()
    with torch.no_grad():
        norm.norm.weight.normal_()
        norm.norm.bias.normal_()
    ours = norm(x)
    ref = norm.norm(x.transpose(0, 1).unsqueeze(0)).squeeze(0).transpose(0, 1)
    torch.testing.assert_close(ours, ref, rtol=1e-9, atol=1e-9)
    grad = torch.randn_like(ours)
    g_ours = torch.autograd.grad(ours, x, grad, retain_graph=True)[0]
    g_ref = torch.autograd.grad(ref, x, grad)[0]
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-7, atol=1e-9)
    with torch.no_grad():  # the in-place inference path
        torch.testing.assert_close(norm(x), ref, rtol=1e-9, atol=1e-9)


def reference_kpconv(conv: KPConv, feats, q_points, s_points, neighbors):
    """GeoTransformer's KPConv.forward, literally."""
    s_points = torch.cat([s_points, torch.zeros_like(s_points[:1]) + 1e6], 0)
    neighbors_pts = s_points[neighbors] - q_points.unsqueeze(1)  # (M, H, 3)
    diff = neighbors_pts.unsqueeze(2) - conv.kernel_points  # (M, H, K, 3)
    sq = torch.sum(diff**2, dim=3)
    weights = torch.clamp(1 - torch.sqrt(sq) / conv.sigma, min=0.0).transpose(1, 2)  # (M, K, H)
    padded = torch.cat((feats, torch.zeros_like(feats[:1])), 0)
    neighbor_feats = padded[neighbors]
    weighted = torch.matmul(weights, neighbor_feats).permute(1, 0, 2)  # (K, M, C)
    out = torch.matmul(weighted, conv.weights).sum(0)
    neighbor_num = torch.gt(neighbor_feats.sum(-1), 0.0).sum(-1).clamp(min=1).unsqueeze(1)
    return out / neighbor_num + conv.bias


@pytest.mark.parametrize("grad", [False, True])
def test_kpconv_equals_the_reference_formula(grad):
    g = torch.Generator().manual_seed(0)
    s_points = torch.rand(5000, 3, generator=g)
    q_points = s_points[::3].clone()
    d = torch.cdist(q_points, s_points)
    dist, idx = d.topk(20, dim=1, largest=False)
    idx[dist > 0.06] = len(s_points)  # padded beyond the radius, as the pyramid pads
    conv = KPConv(8, 16, kernel_size=15, radius=0.06, sigma=0.05)
    feats = torch.relu(torch.randn(5000, 8, generator=g))
    feats[::7] = 0.0  # rows whose features sum to 0 are not counted as neighbours
    with torch.set_grad_enabled(grad):
        ours = conv(feats, q_points, s_points, idx)
    ref = reference_kpconv(conv, feats, q_points, s_points, idx)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kernel_size", [15, 7])
def test_kernel_dispositions_spread_over_the_sphere(kernel_size):
    """KPConv's dispositions: a centre point and the others repelled onto a sphere of mean radius 0.66, evenly
    (an attracting potential once collapsed them into two clusters)."""
    from hybridpoint.model.kpconv import _disposition

    kp = _disposition(kernel_size)
    radii = np.linalg.norm(kp, axis=1)
    assert radii[0] == 0 and np.allclose(radii[1:], 0.66, atol=0.03)
    gaps = np.linalg.norm(kp[:, None] - kp[None], axis=-1) + np.eye(kernel_size) * 9
    assert gaps.min() > (0.5 if kernel_size == 15 else 0.6)


def test_shipped_base_disposition_is_the_computed_one():
    from hybridpoint.model.kpconv import _DISPOSITIONS, _disposition

    np.testing.assert_allclose(_DISPOSITIONS[15], _disposition(15), atol=1e-9)


def test_fresh_kernels_are_rotated_jittered_copies_at_the_radius():
    from hybridpoint.model.kpconv import random_kernel_points

    kp = random_kernel_points(15, 0.1, np.random.default_rng(3)).astype(np.float64)
    radii = np.linalg.norm(kp, axis=1)
    assert radii[0] < 0.005 and np.allclose(radii[1:], 0.066, atol=0.006)


def _random_norm(groups: int = 8, channels: int = 64) -> GroupNorm:
    norm = GroupNorm(groups, channels)
    with torch.no_grad():
        norm.norm.weight.normal_()
        norm.norm.bias.normal_()
    return norm


def test_recording_the_reference_share_leaves_the_output_bitwise_the_same():
    torch.manual_seed(1)
    x = torch.randn(3000, 64) * 3.0 + 2.0
    norm = _random_norm()
    split = NormSplit({3000: 1200})
    with torch.no_grad():
        plain = norm(x)
        with norm_split(split):
            recorded = norm(x)
    assert torch.equal(plain, recorded)
    count, mean, m2 = split.moments[0]
    ref = x[:1200].double().view(1200, 8, 8)
    assert count == 1200 * 8
    torch.testing.assert_close(mean, ref.mean((0, 2)), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(m2, ref.var((0, 2), unbiased=False) * count, rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("shift", [0.0, 5.0])
def test_the_source_alone_is_normalised_by_the_statistics_of_the_whole_batch(shift):
    """Replaying: the source's rows (here shifted away from the reference's) come out as they would in the batch
    [reference, source], to float32 round-off."""
    torch.manual_seed(2)
    ref, src = torch.randn(2000, 64), torch.randn(1500, 64) * 2.0 + shift
    norm = _random_norm()
    split = NormSplit({3500: 2000})
    with torch.no_grad():
        with norm_split(split):
            whole = norm(torch.cat([ref, src]))
        with norm_split(NormSplit(split.ref_rows, split.moments, replaying=True)):
            alone = norm(src)
    torch.testing.assert_close(alone, whole[2000:], rtol=1e-5, atol=1e-5)


def _rotation(seed: int) -> torch.Tensor:
    return torch.from_numpy(random_transform(seed, angle_deg=75.0)[:3, :3]).float()


def test_local_frames_make_kpconv_invariant_to_rotation():
    g = torch.Generator().manual_seed(1)
    s_points = torch.rand(3000, 3, generator=g)
    q_points = s_points[::3].clone()
    dist, idx = torch.cdist(q_points, s_points).topk(24, dim=1, largest=False)
    idx[dist > 0.12] = len(s_points)
    feats = torch.relu(torch.randn(3000, 4, generator=g))
    centre = s_points.mean(dim=0).expand(len(q_points), 3)
    R = _rotation(0)
    plain = KPConv(4, 8, kernel_size=15, radius=0.12, sigma=0.1)
    assert (plain(feats, q_points @ R.T, s_points @ R.T, idx) - plain(feats, q_points, s_points, idx)).abs().max() > 1e-2
    conv = KPConv(4, 8, kernel_size=15, radius=0.12, sigma=0.1, local_frames=True)
    out = conv(feats, q_points, s_points, idx, query_normals(q_points, s_points, idx, centre, 0.12))
    q, s, c = q_points @ R.T, s_points @ R.T, centre @ R.T
    torch.testing.assert_close(conv(feats, q, s, idx, query_normals(q, s, idx, c, 0.12)), out, rtol=1e-3, atol=1e-4)
    assert not torch.allclose(out, plain(feats, q_points, s_points, idx))
    with pytest.raises(ValueError, match="normals"):
        conv(feats, q_points, s_points, idx)


def test_local_normals_point_to_the_centre_and_turn_with_the_cloud():
    from hybridpoint.model.kpconv import local_normals

    g = torch.Generator().manual_seed(2)
    rel = torch.randn(50, 20, 3, generator=g) * torch.tensor([1.0, 0.6, 0.05])  # flat patches, normal ±z
    valid = torch.ones(50, 20, dtype=torch.bool)
    valid[:, 15:] = False
    towards = torch.randn(50, 3, generator=g)
    n = local_normals(rel, valid, 5.0, towards)  # (50, 3)
    torch.testing.assert_close(n.norm(dim=1), torch.ones(50))
    assert torch.all(n[:, 2].abs() > 0.95) and torch.all((n * towards).sum(1) >= 0)
    R = _rotation(3)
    torch.testing.assert_close(local_normals(rel @ R.T, valid, 5.0, towards @ R.T), n @ R.T, atol=1e-4, rtol=0)


def test_local_shape_tells_lines_planes_and_blobs_apart_whatever_their_orientation():
    g = torch.Generator().manual_seed(4)
    scales = {"line": [1.0, 0.02, 0.02], "plane": [1.0, 1.0, 0.02], "blob": [1.0, 1.0, 1.0]}
    valid = torch.ones(40, 300, dtype=torch.bool)
    valid[:, 250:] = False
    R = _rotation(5)
    for column, (name, scale) in enumerate(scales.items()):
        rel = torch.randn(40, 300, 3, generator=g) * torch.tensor(scale)
        shape = local_shape(rel, valid, 10.0)  # (40, 3): linearity, planarity, scattering
        torch.testing.assert_close(shape.sum(1), torch.ones(40))
        assert torch.all(shape.argmax(1) == column), name
        torch.testing.assert_close(local_shape(rel @ R.T, valid, 10.0), shape, atol=1e-4, rtol=0)
    assert torch.equal(local_shape(torch.zeros(2, 5, 3), torch.zeros(2, 5, dtype=torch.bool), 1.0),
                       torch.zeros(2, 3))  # no neighbours: no shape, no NaN
