"""Stage-by-stage equality with the reference (shared/parity), each stage fed the reference's stored inputs.

Tolerances (parity README §4): features rtol/atol 1e-4 (summation order inside KPConv, GroupNorm over ~1e4
points and matmuls differs between kernels); integer outputs exact; Sinkhorn |Δ| ≤ 2e-4·max(1, |v|) in the
log domain; LGR transform atol 1e-4 (rotation) and 1e-4 × scene scale (translation).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridpoint.config import get_config
from hybridpoint.model.checkpoint import load_checkpoint
from hybridpoint.model.matching import dual_classes_matching, spectral_matching_scores, superpoint_matching
from hybridpoint.registration.lgr import local_to_global_registration
from tests.conftest import Case

torch.set_num_threads(2)
_MODELS: dict[str, torch.nn.Module] = {}


def model_for(case: Case):
    if case.name not in _MODELS:
        model = load_checkpoint(case.root / "weights.pth.tar", config=case.root / "config.json")
        _MODELS[case.name] = model.eval()
    return _MODELS[case.name]


def t(x):
    return torch.from_numpy(np.ascontiguousarray(x))


def stored_batch(case: Case) -> dict:
    s = case.config["backbone"]["num_stages"]
    get = lambda k: t(case.get("preprocess", k))  # noqa: E731
    return {
        "points": [get(f"points_{i}") for i in range(s)],
        "lengths": [get(f"lengths_{i}") for i in range(s)],
        "neighbors": [get(f"neighbors_{i}") for i in range(s)],
        "subsampling": [get(f"subsampling_{i}") for i in range(s - 1)],
        # upsampling_0 is stored as a subset only and is not used by the backbone.
        "upsampling": [None] + [get(f"upsampling_{i}") for i in range(1, s - 1)],
        "features": get("features"),
    }


def assert_close(actual, expected, rtol=1e-4, atol=1e-4, what=""):
    actual = actual.detach().cpu().numpy() if isinstance(actual, torch.Tensor) else np.asarray(actual)
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=atol, err_msg=what)


def test_weights_load_bitwise(case):
    model = model_for(case)
    state = torch.load(case.root / "weights.pth.tar", map_location="cpu", weights_only=True)["model"]
    own = model.state_dict()
    assert list(own) == list(state)
    for key, value in state.items():
        assert torch.equal(own[key], value), key
    assert sum(p.numel() for p in model.parameters()) == case.config["num_parameters"]


def test_backbone_features(case):
    model = model_for(case)
    batch = stored_batch(case)
    with torch.no_grad():
        feats = model.backbone(batch["features"], batch["points"], batch["neighbors"], batch["subsampling"],
                               batch["upsampling"])
    s = case.config["backbone"]["num_stages"]
    for level in range(1, s):
        key = f"backbone_feats_level{level}"
        if level == 1:
            if "ref_feats_f" in case.npz("model_eval").files:
                expected = np.concatenate([case.get("model_eval", "ref_feats_f"), case.get("model_eval", "src_feats_f")])
                assert_close(feats[0], expected, what=key)
            else:
                n_ref = int(case.get("preprocess", "lengths_1")[0])
                for side, part in (("ref", feats[0][:n_ref]), ("src", feats[0][n_ref:])):
                    rows = case.get("model_eval", f"{side}_feats_f__rows")
                    assert_close(part[rows], case.get("model_eval", f"{side}_feats_f__subset"), what=key)
        elif key in case.npz("model_eval").files:
            assert_close(feats[level - 1], case.get("model_eval", key), what=key)
        else:
            rows = case.get("model_eval", f"{key}__rows")
            assert_close(feats[level - 1][rows], case.get("model_eval", f"{key}__subset"), what=key)


def test_transformer(case):
    model = model_for(case)
    s = case.config["backbone"]["num_stages"]
    feats_c = t(case.get("model_eval", f"backbone_feats_level{s - 1}"))
    ref_c, src_c = t(case.get("model_eval", "ref_points_c")), t(case.get("model_eval", "src_points_c"))
    n = ref_c.shape[0]
    trace: list = []
    with torch.no_grad():
        ref, src = model.transformer(ref_c[None], src_c[None], feats_c[None, :n], feats_c[None, n:], trace=trace)
    files = case.npz("model_eval").files
    if "transformer_ref_embedding_sub16" in files:
        (ref_emb, src_emb), (ref_in, src_in) = trace[0], trace[1]
        assert_close(ref_emb[0, :16, :16], case.get("model_eval", "transformer_ref_embedding_sub16"), what="embedding")
        assert_close(src_emb[0, :16, :16], case.get("model_eval", "transformer_src_embedding_sub16"), what="embedding")
        assert_close(ref_in[0], case.get("model_eval", "transformer_in_proj_ref"), what="in_proj")
        assert_close(src_in[0], case.get("model_eval", "transformer_in_proj_src"), what="in_proj")
        for j, (r, sr) in enumerate(trace[2:]):
            assert_close(r[0], case.get("model_eval", f"transformer_layer{j}_ref"), what=f"layer {j}")
            assert_close(sr[0], case.get("model_eval", f"transformer_layer{j}_src"), what=f"layer {j}")
    assert_close(ref[0], case.get("model_eval", "transformer_ref_feats_out"))
    assert_close(src[0], case.get("model_eval", "transformer_src_feats_out"))
    assert_close(torch.nn.functional.normalize(ref[0], dim=1), case.get("model_eval", "ref_feats_c"))


def test_coarse_matching(case):
    """Fed the stored normalised features: top-k lists, budget split, SM mask and the final node pairs."""
    model = model_for(case)
    ev = lambda k: case.get("model_eval", k)  # noqa: E731
    ref_f, src_f = t(ev("ref_feats_c")), t(ev("src_feats_c"))
    ref_m, src_m = t(ev("ref_node_masks")), t(ev("src_node_masks"))
    ref_c, src_c = t(ev("ref_points_c")), t(ev("src_points_c"))
    cfg = model.cfg.coarse
    if cfg.dual_matching:
        rs, ss = int(ev("ref_length_iss")), int(ev("src_length_iss"))
        m = dual_classes_matching(ref_f, src_f, ref_c, src_c, ref_m, src_m, rs, ss, cfg)
        assert m.debug["iss_select"] == int(ev("iss_select"))
        assert m.debug["sup_select"] == int(ev("sup_select"))
        for name in ("sal", "nonsal"):
            r, s, v = m.debug[f"coarse_{name}"]
            np.testing.assert_array_equal(r.numpy(), ev(f"coarse_{name}_ref_indices_local"))
            np.testing.assert_array_equal(s.numpy(), ev(f"coarse_{name}_src_indices_local"))
            assert_close(v, ev(f"coarse_{name}_scores"), rtol=1e-4, atol=1e-9)
        np.testing.assert_array_equal(m.debug["sm_mask"].numpy(), ev("sm_mask"))
        compat, eig = spectral_matching_scores(t(ev("sm_corr"))[0, :, :3], t(ev("sm_corr"))[0, :, 3:])
        assert_close(compat, ev("sm_compatibility")[0], rtol=1e-4, atol=1e-4)
        assert_close(eig, ev("sm_leading_eig")[0], rtol=1e-4, atol=1e-6)
    else:
        m_r, m_s, m_v = superpoint_matching(ref_f, src_f, ref_m, src_m, cfg.num_correspondences, True)
        np.testing.assert_array_equal(m_r.numpy(), ev("coarse_ref_indices"))
        np.testing.assert_array_equal(m_s.numpy(), ev("coarse_src_indices"))
        assert_close(m_v, ev("coarse_scores"), rtol=1e-4, atol=1e-9)
        m = dual_classes_matching(ref_f, src_f, ref_c, src_c, ref_m, src_m, 0, 0, cfg)
    np.testing.assert_array_equal(m.ref_indices.numpy(), ev("ref_node_corr_indices"))
    np.testing.assert_array_equal(m.src_indices.numpy(), ev("src_node_corr_indices"))
    assert_close(m.scores, ev("node_corr_scores"), rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("fast", [True, False], ids=["exp-domain", "log-domain"])
def test_sinkhorn(case, fast):
    if not fast and case.name != "geotransformer_3dmatch_small":
        pytest.skip("the log-domain (training) path is checked on the smallest case and the units (it is slow)")
    model = model_for(case)
    ev = lambda k: case.get("model_eval", k)  # noqa: E731
    with torch.no_grad():
        out = model.optimal_transport(t(ev("sinkhorn_input_scores")), t(ev("ref_node_corr_knn_masks")),
                                      t(ev("src_node_corr_knn_masks")), fast=fast).numpy()
    _check_sinkhorn(out, ev("matching_scores"))


def _check_sinkhorn(out, expected):
    valid = expected > -1e11
    assert np.array_equal(valid, out > -1e11)
    err = np.abs(out[valid] - expected[valid]) / np.maximum(1.0, np.abs(expected[valid]))
    assert err.max() <= 2e-4, err.max()


@pytest.mark.parametrize("alpha_key", ["alpha1", "alpha037"])
@pytest.mark.parametrize("fast", [True, False], ids=["exp-domain", "log-domain"])
def test_sinkhorn_units(alpha_key, fast):
    case = Case("hybridpoint_3dmatch")
    u = case.npz("units")
    from hybridpoint.model.sinkhorn import LearnableLogOptimalTransport

    ot = LearnableLogOptimalTransport(int(u["sinkhorn_num_iterations"]))
    with torch.no_grad():
        ot.alpha.fill_(float(u[f"sinkhorn_{alpha_key}_alpha"]))
        out = ot(t(u["sinkhorn_scores"]), t(u["sinkhorn_row_masks"]), t(u["sinkhorn_col_masks"]), fast=fast)
    _check_sinkhorn(out.numpy(), u[f"sinkhorn_{alpha_key}_output"])


def test_spectral_matching_units(case):
    if not case.has("units"):
        pytest.skip("no units for this case")
    u = case.npz("units")
    from hybridpoint.model.matching import spectral_matching_mask

    for prefix in ("sm", "sm_n7"):
        corr = t(u[f"{prefix}_corr"])[0]
        compat, eig = spectral_matching_scores(corr[:, :3], corr[:, 3:])
        assert_close(compat, u[f"{prefix}_compatibility"][0], rtol=1e-4, atol=1e-4)
        assert_close(eig, u[f"{prefix}_leading_eig"][0], rtol=1e-4, atol=1e-6)
        mask = spectral_matching_mask(corr[:, :3], corr[:, 3:])
        np.testing.assert_array_equal(mask.numpy(), u[f"{prefix}_pred_labels"][0] > 0.5)


def _lgr_inputs(case: Case):
    ev = lambda k: t(case.get("model_eval", k))  # noqa: E731
    return (ev("ref_node_corr_knn_points"), ev("src_node_corr_knn_points"), ev("ref_node_corr_knn_masks"),
            ev("src_node_corr_knn_masks"), ev("matching_scores")[:, :-1, :-1], ev("node_corr_scores"))


def _check_lgr(result, case, ref_pts, src_pts, scores, transform, scale):
    np.testing.assert_array_equal(result.ref_corr_points.numpy(), ref_pts)
    np.testing.assert_array_equal(result.src_corr_points.numpy(), src_pts)
    assert_close(result.corr_scores, scores, rtol=1e-4, atol=1e-6)
    est = result.transform.numpy()
    np.testing.assert_allclose(est[:3, :3], transform[:3, :3], atol=1e-4)
    np.testing.assert_allclose(est[:3, 3], transform[:3, 3], atol=1e-4 * scale)


def test_lgr(case):
    model = model_for(case)
    ev = lambda k: case.get("model_eval", k)  # noqa: E731
    result = local_to_global_registration(*_lgr_inputs(case), model.cfg.fine)
    np.testing.assert_array_equal(result.debug["corr_mat_nonzero"].numpy(), ev("lgr_corr_mat_nonzero"))
    np.testing.assert_array_equal(result.debug["chunks"].numpy(), ev("lgr_chunks"))
    np.testing.assert_array_equal(result.debug["local_inlier_counts"].numpy(), ev("lgr_local_inlier_counts"))
    assert result.debug["best_index"] == int(ev("lgr_best_index"))
    scale = 80.0 if "kitti" in case.name else 3.0
    np.testing.assert_allclose(result.debug["local_transforms"].numpy(), ev("lgr_local_transforms"), atol=1e-4 * scale)
    _check_lgr(result, case, ev("ref_corr_points"), ev("src_corr_points"), ev("corr_scores"),
               ev("estimated_transform"), scale)


@pytest.mark.parametrize("variant", ["config", "nonmutual_globalscore", "limit256", "degenerate_no_hypothesis"])
def test_lgr_units(case, variant):
    if not case.has("units"):
        pytest.skip("no units for this case")
    import json

    u = case.npz("units")
    meta = json.loads(str(u["__meta__"]))["lgr"]
    cfg = get_config(case.root / "config.json").fine
    for key, value in meta["variants"][f"lgr_{variant}"].items():
        setattr(cfg, "topk" if key == "k" else key, value)
    result = local_to_global_registration(*_lgr_inputs(case), cfg)
    scale = 80.0 if "kitti" in case.name else 3.0
    p = f"lgr_{variant}_"
    _check_lgr(result, case, u[p + "ref_corr_points"], u[p + "src_corr_points"], u[p + "corr_scores"],
               u[p + "estimated_transform"], scale)
