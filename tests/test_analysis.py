"""CKA and t-SNE analysis: invariances, error handling, figures."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_limits

from torchrl_stitch.analysis import (
    cka_heatmap,
    feature_maps,
    layerwise_cka,
    linear_cka,
    tsne_figure,
    tsne_pair,
)


def _gaussian(n: int, p: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, p))


def _orthogonal(p: int, seed: int = 1) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((p, p)))
    return q


def _mlp() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 4))


@pytest.mark.parametrize("debiased", [True, False])
def test_cka_invariances(debiased):
    x = _gaussian(100, 10)
    assert linear_cka(x, x, debiased) == pytest.approx(1.0, abs=1e-6)
    assert linear_cka(x, x @ _orthogonal(10), debiased) == pytest.approx(1.0, abs=1e-6)
    assert linear_cka(x, 3.7 * x, debiased) == pytest.approx(1.0, abs=1e-6)
    assert linear_cka(x, x + 5.0, debiased) == pytest.approx(1.0, abs=1e-6)


def test_cka_torch_any_dtype_and_flattening():
    x = torch.from_numpy(_gaussian(50, 12)).to(torch.float16)
    assert linear_cka(x.reshape(50, 3, 4), x.float()) == pytest.approx(1.0, abs=1e-6)


def test_cka_independent_near_zero():
    assert abs(linear_cka(_gaussian(500, 20, 0), _gaussian(500, 20, 1))) < 0.05


def test_cka_symmetric():
    x, y = _gaussian(60, 5, 0), _gaussian(60, 7, 1)
    y = y + x[:, :1]
    for debiased in (True, False):
        assert linear_cka(x, y, debiased) == pytest.approx(linear_cka(y, x, debiased), abs=1e-12)


def test_cka_gram_and_feature_paths_agree():
    # p * q > n * n takes the Gram-matrix path, p * q < n * n the cross-covariance path
    x = _gaussian(20, 30)
    y = x @ _gaussian(30, 40, 2)
    small = linear_cka(x[:, :3], y[:, :3])
    wide = linear_cka(
        np.hstack([x[:, :3], np.zeros((20, 30))]), np.hstack([y[:, :3], np.zeros((20, 30))])
    )
    assert small == pytest.approx(wide, abs=1e-9)


@pytest.mark.parametrize(
    ("x", "y", "kwargs", "match"),
    [
        (np.ones((10, 3)), np.ones((11, 3)), {}, "same number of samples"),
        (_gaussian(3, 2), _gaussian(3, 2), {}, "at least 4 samples"),
        (np.full((10, 3), np.nan), _gaussian(10, 3), {}, "NaN or Inf"),
        (_gaussian(10, 3), np.full((10, 3), np.inf), {}, "NaN or Inf"),
        (np.ones((10, 3)), _gaussian(10, 3), {}, "x has zero variance"),
        (_gaussian(10, 3), np.full((10, 2), 0.1), {"debiased": False}, "y has zero variance"),
    ],
)
def test_cka_bad_inputs(x, y, kwargs, match):
    with pytest.raises(ValueError, match=match):
        linear_cka(x, y, **kwargs)


def test_layerwise_cka_mlp_with_itself():
    model = _mlp()
    names = ["0", "1", "2"]
    feats = feature_maps(model, names, torch.randn(64, 8))
    assert list(feats) == names and feats["0"].shape == (64, 16)
    names_a, names_b, matrix = layerwise_cka(feats, feats)
    assert names_a == names_b == names
    assert matrix.shape == (3, 3)
    np.testing.assert_allclose(np.diag(matrix), 1.0, atol=1e-6)
    np.testing.assert_allclose(matrix, matrix.T, atol=1e-12)


@pytest.mark.parametrize("debiased", [True, False])
def test_layerwise_cka_equals_pairwise_linear_cka(debiased):
    # the Gram-matrix path of layerwise_cka against linear_cka's, layers narrower and wider
    # than the number of samples
    x = _gaussian(30, 5)
    a = {"narrow": x, "wide": np.hstack([x, _gaussian(30, 60, 1)])}
    b = {"mixed": x @ _gaussian(5, 5, 2) + 0.5 * _gaussian(30, 5, 3), "other": _gaussian(30, 40, 4)}
    names_a, names_b, matrix = layerwise_cka(a, b, debiased)
    expected = [[linear_cka(a[i], b[j], debiased) for j in names_b] for i in names_a]
    np.testing.assert_allclose(matrix, expected, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match=r"features_a\['narrow'\] and features_b\['x'\] must"):
        layerwise_cka(a, {"x": _gaussian(31, 5)})


def test_feature_maps_removes_hooks_and_survives_inplace():
    model = torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.ReLU(inplace=True))
    x = torch.randn(32, 4)
    feats = feature_maps(model, ["0"], x)
    torch.testing.assert_close(feats["0"], model[0](x).detach())
    assert (feats["0"] < 0).any()
    assert not model[0]._forward_hooks


def test_feature_maps_errors():
    model = _mlp()
    with pytest.raises(ValueError, match=r"unknown layer\(s\) \['conv9'\]; valid names"):
        feature_maps(model, ["conv9"], torch.randn(4, 8))
    relu = torch.nn.ReLU()
    shared = torch.nn.Sequential(relu, torch.nn.Linear(8, 8), relu)
    with pytest.raises(ValueError, match="exactly once"):
        feature_maps(shared, ["0"], torch.randn(4, 8))
    assert not relu._forward_hooks


def test_cka_heatmap_png(tmp_path):
    names = ["a", "b"]
    path = cka_heatmap(
        tmp_path / "sub" / "cka.png",
        names,
        ["c", "d", "e"],
        np.array([[1.0, 0.5, 0.2], [0.4, 0.9, 0.1]]),
        title="t",
    )
    assert path.exists() and path.stat().st_size > 0
    with pytest.raises(ValueError, match="does not match the names"):
        cka_heatmap(tmp_path / "bad.png", names, names, np.zeros((3, 2)))


def _blobs(n_per: int = 50, p: int = 10) -> np.ndarray:
    rng = np.random.default_rng(0)
    centres = 10.0 * rng.standard_normal((3, p))
    return np.concatenate([c + rng.standard_normal((n_per, p)) for c in centres])


def test_tsne_pair_orthogonal_agreement_and_figure(tmp_path):
    z_a = _blobs()
    z_b = torch.from_numpy(z_a @ _orthogonal(10)).float()
    # one OpenMP thread: on a shared, busy CPU, spin-waiting threads slow Barnes-Hut t-SNE ~100x
    with threadpool_limits(limits=1, user_api="openmp"):
        result = tsne_pair(z_a, z_b, n_clusters=3)
    assert result["embedding_a"].shape == result["embedding_b"].shape == (150, 2)
    assert result["labels"].shape == (150,) and result["labels"].dtype == np.int64
    assert result["agreement"] > 0.9
    path = tsne_figure(tmp_path / "fig" / "tsne.png", result, title="same latents, rotated")
    assert path.exists() and path.stat().st_size > 0


def test_tsne_pair_bad_inputs():
    with pytest.raises(ValueError, match="same number of samples"):
        tsne_pair(_gaussian(10, 2), _gaussian(12, 2))
    with pytest.raises(ValueError, match="n_clusters must be between 2"):
        tsne_pair(_gaussian(10, 2), _gaussian(10, 2), n_clusters=11)
