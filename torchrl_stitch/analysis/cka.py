"""Linear Centered Kernel Alignment (CKA, Kornblith et al. 2019) between representations.

For two representations ``X`` (n, p) and ``Y`` (n, q) of the same n inputs, with linear kernels
``K = X X^T`` and ``L = Y Y^T``::

    CKA(X, Y) = HSIC(K, L) / sqrt(HSIC(K, K) * HSIC(L, L))

- biased (``debiased=False``): ``HSIC(K, L) = tr(K H L H) / (n - 1)^2`` with ``H`` the centring
  matrix, which for centred features gives ``||Y^T X||_F^2 / (||X^T X||_F ||Y^T Y||_F)``;
- debiased (``debiased=True``, the default): the unbiased U-statistic of Song et al. (2012),
  used for CKA by Nguyen et al. (2021). With ``K~`` and ``L~`` the Gram matrices with their
  diagonals set to zero and ``1`` the all-ones vector::

      HSIC_u(K, L) = [tr(K~ L~) + (1^T K~ 1)(1^T L~ 1) / ((n-1)(n-2))
                      - 2 / (n-2) * 1^T K~ L~ 1] / (n (n-3))

  It needs n >= 4. The biased estimator drifts upwards with p/n (independent data does not
  score 0); the debiased one stays near 0 for independent data.

Both are invariant to orthogonal transforms, isotropic scaling and translation of either
representation. Everything is computed in float64; :func:`linear_cka` forms no n x n matrix
when the feature dimensions are smaller than n, :func:`layerwise_cka` forms one per layer.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchrl_stitch.figures import save_figure  # noqa: E402


def to_matrix(x: torch.Tensor | np.ndarray, name: str = "input") -> np.ndarray:
    """A float64 (n, features) array of a (n, ...) tensor or array: more than two dims are
    flattened to (n, -1), one dim is read as (n, 1). Raises ValueError on NaN/Inf."""
    if isinstance(x, torch.Tensor):
        x = x.detach().to(device="cpu", dtype=torch.float64).numpy()
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 0:
        raise ValueError(f"{name} must have a sample dimension (n, ...), got a scalar")
    x = x.reshape(x.shape[0], -1)
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or Inf values")
    return x


def _trace_product(x: np.ndarray, y: np.ndarray) -> float:
    """``tr(X X^T Y Y^T) = ||X^T Y||_F^2``, via the cheaper of the n x n Gram matrices or the
    p x q cross-covariance."""
    n, p, q = x.shape[0], x.shape[1], y.shape[1]
    if n * n < p * q:
        return float(np.sum((x @ x.T) * (y @ y.T)))
    return float(np.sum((x.T @ y) ** 2))


def _hsic(x: np.ndarray, y: np.ndarray, debiased: bool) -> float:
    """HSIC of linear kernels on centred features ``x`` and ``y``, up to a factor common to
    every call with the same n (it cancels in CKA)."""
    if not debiased:
        return _trace_product(x, y)
    n = x.shape[0]
    diag_k = np.einsum("ij,ij->i", x, x)
    diag_l = np.einsum("ij,ij->i", y, y)
    # K~ 1 = K 1 - diag(K), and likewise for L
    k_ones = x @ x.sum(0) - diag_k
    l_ones = y @ y.sum(0) - diag_l
    trace = _trace_product(x, y) - float(diag_k @ diag_l)
    return _debias(trace, k_ones, l_ones, n)


def _hsic_gram(gram_x: np.ndarray, gram_y: np.ndarray, debiased: bool) -> float:
    """:func:`_hsic` from the Gram matrices ``X X^T`` and ``Y Y^T`` of centred features (the
    same value, in O(n^2) once the Gram matrices are formed)."""
    if not debiased:
        return float(np.sum(gram_x * gram_y))
    diag_k, diag_l = np.diag(gram_x), np.diag(gram_y)
    trace = float(np.sum(gram_x * gram_y)) - float(diag_k @ diag_l)
    return _debias(trace, gram_x.sum(1) - diag_k, gram_y.sum(1) - diag_l, gram_x.shape[0])


def _debias(trace: float, k_ones: np.ndarray, l_ones: np.ndarray, n: int) -> float:
    """The U-statistic of the module docstring from ``tr(K~ L~)``, ``K~ 1`` and ``L~ 1``."""
    return (
        trace
        + float(k_ones.sum()) * float(l_ones.sum()) / ((n - 1) * (n - 2))
        - 2.0 / (n - 2) * float(k_ones @ l_ones)
    ) / (n * (n - 3))


def _centred(x: np.ndarray, name: str, debiased: bool) -> np.ndarray:
    """``x`` (a :func:`to_matrix`) centred, refusing what CKA is undefined on."""
    n = x.shape[0]
    min_n = 4 if debiased else 2
    if n < min_n:
        raise ValueError(
            f"{'debiased' if debiased else 'biased'} CKA needs at least {min_n} samples, got {n}"
        )
    if x.shape[1] == 0 or np.ptp(x, axis=0).max() == 0:
        raise ValueError(
            f"{name} has zero variance: every feature is constant across the "
            f"{n} samples, so CKA is undefined"
        )
    return x - x.mean(0)


def _normalise(hsic_xy: float, hsic_xx: float, hsic_yy: float, n: int, names: str) -> float:
    if hsic_xx <= 0 or hsic_yy <= 0:
        raise ValueError(
            f"debiased self-HSIC is not positive ({names}: {hsic_xx:.3g}, {hsic_yy:.3g}) "
            f"with n = {n}: use more samples or debiased=False"
        )
    return hsic_xy / float(np.sqrt(hsic_xx * hsic_yy))


def _same_n(n_x: int, n_y: int, names: str = "x and y") -> None:
    if n_x != n_y:
        raise ValueError(f"{names} must hold the same number of samples, got {n_x} and {n_y}")


def linear_cka(
    x: torch.Tensor | np.ndarray, y: torch.Tensor | np.ndarray, debiased: bool = True
) -> float:
    """Linear CKA between ``x`` (n, ...) and ``y`` (n, ...), two representations of the same n
    inputs in the same order (see the module docstring for both estimators). 1 for
    representations equal up to an orthogonal transform, isotropic scaling and translation."""
    x, y = to_matrix(x, "x"), to_matrix(y, "y")
    _same_n(x.shape[0], y.shape[0])
    x, y = _centred(x, "x", debiased), _centred(y, "y", debiased)
    return _normalise(
        _hsic(x, y, debiased),
        _hsic(x, x, debiased),
        _hsic(y, y, debiased),
        x.shape[0],
        "x, y",
    )


def layerwise_cka(
    features_a: Mapping[str, torch.Tensor],
    features_b: Mapping[str, torch.Tensor],
    debiased: bool = True,
) -> tuple[list[str], list[str], np.ndarray]:
    """CKA between every layer of model A and every layer of model B, each value a (n, ...)
    representation of the same n inputs. Returns the layer names of A and of B and the
    (len(names_a), len(names_b)) matrix, row i column j being CKA(A[i], B[j]).

    Each layer's n x n Gram matrix is formed once (n is a few hundred inputs for a figure),
    so the whole matrix costs one pass over every layer's features, not one per pair."""
    if not features_a or not features_b:
        raise ValueError(
            f"layerwise_cka needs at least one layer per model, got "
            f"{len(features_a)} and {len(features_b)}"
        )
    names_a, names_b = list(features_a), list(features_b)
    first = f"features_a[{names_a[0]!r}]"
    grams = {}
    for side, features in (("a", features_a), ("b", features_b)):
        for layer, value in features.items():
            name = f"features_{side}[{layer!r}]"
            x = to_matrix(value, name)
            n = grams["a", names_a[0]].shape[0] if grams else x.shape[0]
            _same_n(n, x.shape[0], f"{first} and {name}")
            x = _centred(x, name, debiased)
            grams[side, layer] = x @ x.T
    self_hsic = {key: _hsic_gram(gram, gram, debiased) for key, gram in grams.items()}
    matrix = np.array(
        [
            [
                _normalise(
                    _hsic_gram(grams["a", a], grams["b", b], debiased),
                    self_hsic["a", a],
                    self_hsic["b", b],
                    n,
                    f"{a!r}, {b!r}",
                )
                for b in names_b
            ]
            for a in names_a
        ]
    )
    return names_a, names_b, matrix


def feature_maps(
    module: torch.nn.Module, layer_names: Sequence[str], *inputs: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Outputs of the named submodules (names as in ``module.named_modules()``) when running
    ``module(*inputs)`` under ``no_grad``; the first tensor of a tuple/list output. The module's
    train/eval mode is left as is: call ``module.eval()`` first to freeze dropout and
    batch-norm statistics. Each named submodule must run exactly once in the forward pass."""
    if not layer_names:
        raise ValueError("feature_maps needs at least one layer name")
    modules = dict(module.named_modules())
    unknown = [name for name in layer_names if name not in modules]
    if unknown:
        valid = [name for name in modules if name]
        raise ValueError(f"unknown layer(s) {unknown}; valid names: {valid}")
    outputs: dict[str, list[torch.Tensor]] = {name: [] for name in layer_names}

    def hook_for(name: str):
        def hook(_module, _args, output):
            if isinstance(output, (tuple, list)):
                output = next((o for o in output if isinstance(o, torch.Tensor)), None)
            if not isinstance(output, torch.Tensor):
                raise TypeError(f"layer {name!r} returned no tensor to record")
            # clone: a later in-place op (e.g. ReLU(inplace=True)) must not change the record
            outputs[name].append(output.detach().clone())

        return hook

    handles = [modules[name].register_forward_hook(hook_for(name)) for name in outputs]
    try:
        with torch.no_grad():
            module(*inputs)
    finally:
        for handle in handles:
            handle.remove()
    counts = {name: len(out) for name, out in outputs.items() if len(out) != 1}
    if counts:
        raise ValueError(f"each layer must run exactly once per forward pass; run counts: {counts}")
    return {name: out[0] for name, out in outputs.items()}


def cka_heatmap(
    path: str | Path,
    names_a: Sequence[str],
    names_b: Sequence[str],
    matrix: np.ndarray,
    title: str = "",
    label_a: str = "model A",
    label_b: str = "model B",
) -> Path:
    """PNG heat-map of a layerwise CKA matrix: layers of A as rows, of B as columns, each cell
    annotated with its value, colour scale fixed to [0, 1]."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (len(names_a), len(names_b)):
        raise ValueError(
            f"matrix shape {matrix.shape} does not match the names: expected "
            f"({len(names_a)}, {len(names_b)})"
        )
    fig, ax = plt.subplots(figsize=(1.5 + 0.7 * len(names_b), 1.2 + 0.6 * len(names_a)))
    image = ax.imshow(matrix, cmap="magma", vmin=0.0, vmax=1.0, interpolation="nearest")
    for i in range(matrix.shape[0]):
        for j in range(matrix.shape[1]):
            value = matrix[i, j]
            ax.text(
                j,
                i,
                f"{value:.2f}",
                ha="center",
                va="center",
                fontsize=7,
                color="black" if value > 0.6 else "white",
            )
    ax.set_xticks(range(len(names_b)), names_b, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(names_a)), names_a, fontsize=8)
    ax.set_xlabel(label_b)
    ax.set_ylabel(label_a)
    fig.colorbar(image, ax=ax, label="CKA")
    if title:
        ax.set_title(title, fontsize=10)
    return save_figure(fig, path, dpi=120)
