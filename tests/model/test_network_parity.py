"""Stage-by-stage equality with the reference (shared/parity), each stage fed the reference's stored inputs.

Tolerances come from tests/parity_tolerances.py (features and transformer 1e-4, Sinkhorn 2e-4·max(1, |v|) in
the log domain, SM compatibility scaled by eps32·|d|). Discrete outputs (top-k lists, the SM mask, LGR's
hypothesis choice) are compared on their own, fed the stored upstream values: exactly on the platform the
vectors came from, elsewhere with differences allowed only at genuine near-ties. LGR hypotheses fitted to
degenerate patches (collinear or coincident points: the rotation is undetermined) are judged by their fit on
their own chunk; the others, and the final transform, by a tolerance scaled by their conditioning.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hybridpoint.config import get_config
from hybridpoint.model.matching import (
    dual_classes_matching,
    leading_eigenvector,
    spectral_matching_mask,
    spectral_matching_scores,
    superpoint_matching,
)
from hybridpoint.registration.lgr import local_to_global_registration
from tests.conftest import PARITY_CASES, UNITS_CASES, Case, model_for
from tests.parity_tolerances import (
    TOLERANCES,
    assert_topk_equivalent,
    assert_within,
    procrustes_conditioning,
    sm_compatibility_atol,
    weighted_fit,
)

torch.set_num_threads(2)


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


def assert_close(actual, expected, tol: str = "features", what=""):
    actual = actual.detach().cpu().numpy() if isinstance(actual, torch.Tensor) else np.asarray(actual)
    entry = TOLERANCES[tol]
    np.testing.assert_allclose(actual, expected, rtol=entry.rtol, atol=entry.atol, err_msg=what)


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


# Measured on the 2-core development VM under load: the GeoTransformer case's transformer takes ~50 s.
TRANSFORMER_RUNS = [pytest.param(n, marks=pytest.mark.slow) if n == "geotransformer_3dmatch_small" else n
                    for n in PARITY_CASES]


@pytest.mark.parametrize("case", TRANSFORMER_RUNS, indirect=True)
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
    def close(actual, key: str, what: str) -> None:
        assert_close(actual, case.get("model_eval", key), tol="transformer", what=what)

    if "transformer_ref_embedding_sub16" in files:
        (ref_emb, src_emb), (ref_in, src_in) = trace[0], trace[1]
        close(ref_emb[0, :16, :16], "transformer_ref_embedding_sub16", "embedding")
        close(src_emb[0, :16, :16], "transformer_src_embedding_sub16", "embedding")
        close(ref_in[0], "transformer_in_proj_ref", "in_proj")
        close(src_in[0], "transformer_in_proj_src", "in_proj")
        for j, (r, sr) in enumerate(trace[2:]):
            close(r[0], f"transformer_layer{j}_ref", f"layer {j}")
            close(sr[0], f"transformer_layer{j}_src", f"layer {j}")
    close(ref[0], "transformer_ref_feats_out", "output")
    close(src[0], "transformer_src_feats_out", "output")
    close(torch.nn.functional.normalize(ref[0], dim=1), "ref_feats_c", "normalised output")


def _pairs(r, s) -> list[tuple[int, int]]:
    return list(zip(np.asarray(r).tolist(), np.asarray(s).tolist()))


def _check_topk(ours, ref, what: str, bitwise: bool) -> set:
    """``ours`` / ``ref``: (ref indices, src indices, scores) best first. Scores of the common pairs within
    the score tolerance; the lists equal up to near-ties. Returns the pairs selected by one side only."""
    o, r = _pairs(ours[0], ours[1]), _pairs(ref[0], ref[1])
    o_v = np.asarray(ours[2].numpy() if isinstance(ours[2], torch.Tensor) else ours[2], np.float64)
    scores = dict(zip(o, o_v)) | dict(zip(r, np.asarray(ref[2], np.float64)))  # the reference's where both
    common = [p for p in o if p in set(r)]
    tol = TOLERANCES["coarse_scores"]
    np.testing.assert_allclose([dict(zip(o, o_v))[p] for p in common], [scores[p] for p in common], rtol=tol.rtol,
                               atol=tol.atol, err_msg=what)
    assert_topk_equivalent(o, r, scores, TOLERANCES["coarse_tie"].rtol, exact=bitwise, what=what)
    return set(o) ^ set(r)


def _check_sm(corr: np.ndarray, compat_ref: np.ndarray, eig_ref: np.ndarray, mask_ref: np.ndarray, bitwise: bool,
              what: str) -> None:
    """Spectral matching fed the stored correspondences: M within its conditioning, eigenvector within its
    tolerance, and the top-10 % mask equal up to near-ties of the stored eigenvector."""
    c = t(corr)
    compat, eig = spectral_matching_scores(c[:, :3], c[:, 3:])
    assert_within(compat.numpy(), compat_ref, sm_compatibility_atol(corr), what=f"{what} compatibility")
    # Ten power iterations from ones are not converged, so they carry M's small difference into the eigenvector
    # by a factor that depends on M (8e-4 relative on one KITTI case on an AMD CPU): each side is checked against
    # the same iterations in float64 on its own M, and the two differ by what those float64 iterations say.
    ours64, ref64 = _power_iteration(compat.numpy()), _power_iteration(compat_ref)
    assert_close(eig, ours64, tol="sm_eig", what=f"{what} eigenvector (our iterations)")
    assert_close(eig_ref, ref64, tol="sm_eig", what=f"{what} eigenvector (the reference's iterations)")
    tol = TOLERANCES["sm_eig"]
    carried = np.abs(ours64 - ref64) + 2 * (tol.rtol * np.abs(ref64) + tol.atol)
    assert_within(eig.numpy(), eig_ref, carried, what=f"{what} eigenvector")
    mask = spectral_matching_mask(c[:, :3], c[:, 3:]).numpy()
    by_eig = lambda m: sorted(np.flatnonzero(m).tolist(), key=lambda i: -eig_ref[i])  # noqa: E731
    assert_topk_equivalent(by_eig(mask), by_eig(mask_ref), eig_ref, TOLERANCES["sm_tie"].rtol, atol=carried,
                           exact=bitwise, what=f"{what} mask")


def _power_iteration(compat: np.ndarray) -> np.ndarray:
    """The eigenvector iterations of ``spectral_matching_scores`` in float64 on a given (n, n) compatibility."""
    return leading_eigenvector(torch.as_tensor(np.asarray(compat, np.float64))).numpy()


def test_coarse_matching(case, bitwise):
    """Fed the stored normalised features: each top-k list, the budget split, SM fed the stored candidates,
    and the final node pairs (exact where no upstream near-tie was allowed)."""
    model = model_for(case)
    ev = lambda k: case.get("model_eval", k)  # noqa: E731
    ref_f, src_f = t(ev("ref_feats_c")), t(ev("src_feats_c"))
    ref_m, src_m = t(ev("ref_node_masks")), t(ev("src_node_masks"))
    ref_c, src_c = t(ev("ref_points_c")), t(ev("src_points_c"))
    cfg = model.cfg.coarse
    final_ref = (ev("ref_node_corr_indices"), ev("src_node_corr_indices"), ev("node_corr_scores"))
    if not cfg.dual_matching:
        ours = superpoint_matching(ref_f, src_f, ref_m, src_m, cfg.num_correspondences, True)
        _check_topk(ours, (ev("coarse_ref_indices"), ev("coarse_src_indices"), ev("coarse_scores")), "coarse top-k",
                    bitwise)
        m = dual_classes_matching(ref_f, src_f, ref_c, src_c, ref_m, src_m, 0, 0, cfg)
        _check_topk((m.ref_indices, m.src_indices, m.scores), final_ref, "node pairs", bitwise)
        return
    rs, ss = int(ev("ref_length_iss")), int(ev("src_length_iss"))
    m = dual_classes_matching(ref_f, src_f, ref_c, src_c, ref_m, src_m, rs, ss, cfg)
    iss_select, sup_select = int(ev("iss_select")), int(ev("sup_select"))
    assert (m.debug["iss_select"], m.debug["sup_select"]) == (iss_select, sup_select)
    stored = {name: (ev(f"coarse_{name}_ref_indices_local"), ev(f"coarse_{name}_src_indices_local"),
                     ev(f"coarse_{name}_scores")) for name in ("sal", "nonsal")}
    for name in ("sal", "nonsal"):
        _check_topk(m.debug[f"coarse_{name}"], stored[name], f"{name} top-k", bitwise)
    _check_sm(ev("sm_corr")[0], ev("sm_compatibility")[0], ev("sm_leading_eig")[0], ev("sm_mask"), bitwise, "SM")
    # Final pairs = [salient top iss_select ; SM-kept of the first sup_select non-salient candidates].
    n_sal = m.num_salient_pairs
    cut = lambda x, k: tuple(np.asarray(a[:k]) for a in x)  # noqa: E731
    _check_topk((m.ref_indices[:n_sal], m.src_indices[:n_sal], m.scores[:n_sal]), cut(final_ref, iss_select),
                "salient node pairs", bitwise)
    ours_cand = set(_pairs(m.debug["coarse_nonsal"][0][:sup_select], m.debug["coarse_nonsal"][1][:sup_select]))
    ref_cand = set(_pairs(stored["nonsal"][0][:sup_select], stored["nonsal"][1][:sup_select]))
    ours_kept = set(_pairs(m.ref_indices[n_sal:] - rs, m.src_indices[n_sal:] - ss))
    ref_kept = set(_pairs(final_ref[0][iss_select:] - rs, final_ref[1][iss_select:] - ss))
    if ours_cand == ref_cand:  # SM sees the same set: kept pairs equal up to near-ties of the eigenvector
        eig = dict(zip(_pairs(stored["nonsal"][0][:sup_select], stored["nonsal"][1][:sup_select]),
                       ev("sm_leading_eig")[0].astype(np.float64)))
        by_eig = lambda kept: sorted(kept, key=lambda p: -eig[p])  # noqa: E731
        assert_topk_equivalent(by_eig(ours_kept), by_eig(ref_kept), eig, TOLERANCES["sm_tie"].rtol, exact=bitwise,
                               what="SM-kept node pairs")
    else:  # a near-tie at the candidate cut changed SM's input: only its own invariants remain
        assert ours_kept <= ours_cand and len(ours_kept) == len(ref_kept)


# The log-domain (training) path is checked on the smallest case and the units only (it is slow).
SINKHORN_RUNS = [(name, True) for name in PARITY_CASES] + [("geotransformer_3dmatch_small", False)]


@pytest.mark.parametrize(("case", "fast"), SINKHORN_RUNS, indirect=["case"],
                         ids=[f"{n}-{'exp' if f else 'log'}-domain" for n, f in SINKHORN_RUNS])
def test_sinkhorn(case, fast):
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
    assert err.max() <= TOLERANCES["sinkhorn"].rtol, err.max()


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


@pytest.mark.parametrize("case", UNITS_CASES, indirect=True)
def test_spectral_matching_units(case, bitwise):
    u = case.npz("units")
    for prefix in ("sm", "sm_n7"):
        _check_sm(u[f"{prefix}_corr"][0], u[f"{prefix}_compatibility"][0], u[f"{prefix}_leading_eig"][0],
                  u[f"{prefix}_pred_labels"][0] > 0.5, bitwise, prefix)


def _lgr_inputs(case: Case):
    ev = lambda k: t(case.get("model_eval", k))  # noqa: E731
    return (ev("ref_node_corr_knn_points"), ev("src_node_corr_knn_points"), ev("ref_node_corr_knn_masks"),
            ev("src_node_corr_knn_masks"), ev("matching_scores")[:, :-1, :-1], ev("node_corr_scores"))


def _verification(scores: np.ndarray, cfg) -> np.ndarray:
    """Indices of the correspondences LGR verifies against (all, or the ``correspondence_limit`` best)."""
    if cfg.correspondence_limit is not None and len(scores) > cfg.correspondence_limit:
        return torch.from_numpy(scores).topk(k=cfg.correspondence_limit, largest=True)[1].numpy()
    return np.arange(len(scores))


def _check_transform(ours: np.ndarray, ref: np.ndarray, src_pts, ref_pts, weights, scale: float, what: str) -> str:
    """One Procrustes result against the reference's, fed the same weighted correspondences: always by where
    it maps the weighted src centroid and by its weighted fit (both determined however degenerate the points
    are), and by its parameters where the conditioning-scaled bound is small. Returns how it was judged."""
    cond = procrustes_conditioning(src_pts, ref_pts, weights, scale)
    image = lambda T: T[:3, :3].astype(np.float64) @ cond.centroid + T[:3, 3]  # noqa: E731
    assert_within(image(ours), image(ref), cond.centroid_atol, what=f"{what} image of the src centroid")
    fit_ref = weighted_fit(ref, src_pts, ref_pts, weights)
    assert_within(weighted_fit(ours, src_pts, ref_pts, weights), fit_ref, cond.fit_atol(np.sqrt(fit_ref)),
                  what=f"{what} weighted fit (m²)")
    if cond.rotation_atol > TOLERANCES["lgr_rotation_cap"].atol:
        return "fit"
    assert_within(ours[:3, :3], ref[:3, :3], cond.rotation_atol, what=f"{what} rotation")
    assert_within(ours[:3, 3], ref[:3, 3], cond.translation_atol, what=f"{what} translation")
    return "parameters"


def _check_lgr(result, cfg, ref_pts, src_pts, scores, transform) -> None:
    """Correspondences exact, scores within tolerance, and the final transform judged on the inlier set of the
    stored transform (the set its last refinement was fitted to, up to the refinement having converged)."""
    np.testing.assert_array_equal(result.ref_corr_points.numpy(), ref_pts)
    np.testing.assert_array_equal(result.src_corr_points.numpy(), src_pts)
    assert_close(result.corr_scores, scores, tol="corr_scores")
    ver = _verification(scores, cfg)
    src_v, ref_v, w_v = src_pts[ver], ref_pts[ver], scores[ver]
    inliers = np.linalg.norm(ref_v - (src_v @ transform[:3, :3].T + transform[:3, 3]), axis=1) < cfg.acceptance_radius
    if not inliers.any():  # the reference's final fit then had all-zero weights: the identity, as ours
        np.testing.assert_array_equal(result.transform.numpy(), transform)
        return
    scale = float(np.abs(np.concatenate([src_pts, ref_pts])).max())
    how = _check_transform(result.transform.numpy(), transform, src_v[inliers], ref_v[inliers], w_v[inliers], scale,
                           "final transform")
    print(f"final transform on {int(inliers.sum())} inliers judged by its {how}")


def test_lgr(case, bitwise):
    """Stage by stage: mutual top-k correspondences, chunks, per-patch hypotheses (each judged by what is
    determined), the chosen index, the final correspondences and transform."""
    model = model_for(case)
    ev = lambda k: case.get("model_eval", k)  # noqa: E731
    cfg = model.cfg.fine
    result = local_to_global_registration(*_lgr_inputs(case), cfg)
    np.testing.assert_array_equal(result.debug["corr_mat_nonzero"].numpy(), ev("lgr_corr_mat_nonzero"))
    chunks = ev("lgr_chunks")
    np.testing.assert_array_equal(result.debug["chunks"].numpy(), chunks)
    assert result.debug["best_index"] == int(ev("lgr_best_index"))
    src_pts, ref_pts, scores = ev("src_corr_points"), ev("ref_corr_points"), ev("corr_scores")
    scale = float(np.abs(np.concatenate([src_pts, ref_pts])).max())
    ours_local, ref_local = result.debug["local_transforms"].numpy(), ev("lgr_local_transforms")
    ours_counts, ref_counts = result.debug["local_inlier_counts"].numpy(), ev("lgr_local_inlier_counts")
    ver = _verification(scores, cfg)
    judged = {"parameters": 0, "fit": 0}
    for h, (a, b) in enumerate(chunks):
        how = _check_transform(ours_local[h], ref_local[h], src_pts[a:b], ref_pts[a:b], scores[a:b], scale,
                               f"hypothesis {h}")
        judged[how] += 1
        if how == "parameters":  # its inlier count: a mask of residual < radius under a determined transform
            cond = procrustes_conditioning(src_pts[a:b], ref_pts[a:b], scores[a:b], scale)
            s, r = src_pts[ver].astype(np.float64), ref_pts[ver].astype(np.float64)
            res = np.linalg.norm(r - (s @ ref_local[h][:3, :3].T + ref_local[h][:3, 3]), axis=1)
            bound = 3 * cond.rotation_atol * np.linalg.norm(s, axis=1) + cond.translation_atol + cond.rounding
            borderline = int((np.abs(res - cfg.acceptance_radius) <= bound).sum())
            assert abs(int(ours_counts[h]) - int(ref_counts[h])) <= (0 if bitwise else borderline), h
    print(f"{len(chunks)} hypotheses judged by: {judged}")
    _check_lgr(result, cfg, ref_pts, src_pts, scores, ev("estimated_transform"))


@pytest.mark.parametrize("case", UNITS_CASES, indirect=True)
@pytest.mark.parametrize("variant", ["config", "nonmutual_globalscore", "limit256", "degenerate_no_hypothesis"])
def test_lgr_units(case, variant):
    u = case.npz("units")
    meta = json.loads(str(u["__meta__"]))["lgr"]
    cfg = get_config(case.root / "config.json").fine
    for key, value in meta["variants"][f"lgr_{variant}"].items():
        setattr(cfg, "topk" if key == "k" else key, value)
    result = local_to_global_registration(*_lgr_inputs(case), cfg)
    p = f"lgr_{variant}_"
    _check_lgr(result, cfg, u[p + "ref_corr_points"], u[p + "src_corr_points"], u[p + "corr_scores"],
               u[p + "estimated_transform"])
