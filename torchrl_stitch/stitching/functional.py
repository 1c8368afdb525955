"""Closed-form stitching maps as pure tensor functions (float64 inside, no state).

All fits take paired latents ``z_src`` (m, ...) and ``z_tgt`` (m, ...) of the same ``m`` states
and return the parameters of a map ``T`` with ``T(z_src) ~ z_tgt``.
"""

from __future__ import annotations

import warnings

import torch


def check_pairs(z_src: torch.Tensor, z_tgt: torch.Tensor, min_pairs: int = 2) -> None:
    """Refuse mismatched counts, too few pairs, and NaN/Inf values, naming the problem."""
    if z_src.shape[0] != z_tgt.shape[0]:
        raise ValueError(
            f"paired latents differ in count: {z_src.shape[0]} source vs "
            f"{z_tgt.shape[0]} target rows"
        )
    if z_src.shape[0] < min_pairs:
        raise ValueError(f"too few pairs: {z_src.shape[0]} (at least {min_pairs} needed)")
    for name, z in (("source", z_src), ("target", z_tgt)):
        if not torch.isfinite(z).all():
            raise ValueError(f"{name} latents contain NaN or Inf")


def check_samples(z: torch.Tensor, name: str, min_samples: int = 2) -> None:
    """Refuse too few samples and NaN/Inf values of one unpaired set, naming it."""
    if z.shape[0] < min_samples:
        raise ValueError(f"too few {name} latents: {z.shape[0]} (at least {min_samples} needed)")
    if not torch.isfinite(z).all():
        raise ValueError(f"{name} latents contain NaN or Inf")


def _sqrtm(c: torch.Tensor) -> torch.Tensor:
    """The symmetric square root of a symmetric positive semi-definite matrix."""
    w, u = torch.linalg.eigh(c)
    return (u * w.clamp(min=0).sqrt()) @ u.T


def fit_moments(
    z_src: torch.Tensor, z_tgt: torch.Tensor, eps: float = 1e-6
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unpaired: the affine map ``T(z) = A (z - mu_s) + mu_t`` carrying a Gaussian with the
    source latents' mean ``mu_s`` and covariance ``C_s`` onto one with the target latents'
    (``mu_t``, ``C_t``) at the least squared displacement, the optimal transport map between
    them: ``A = C_s^-1/2 (C_s^1/2 C_t C_s^1/2)^1/2 C_s^-1/2``, symmetric positive
    semi-definite. The two sets need not be the same states, nor as many; ``C_s`` gets
    ``eps`` times its mean eigenvalue on the diagonal. It matches the first two moments only:
    it cannot undo a rotation of the latent that keeps them (another seed's axes), which no
    unpaired map of moments can tell. Returns ``A`` (n, n) and ``b`` (n,) as
    :func:`fit_affine` does (``T(z) = z A^T + b``)."""
    if eps < 0:
        raise ValueError(f"eps must be >= 0, got {eps}")
    x = z_src.reshape(z_src.shape[0], -1).double()
    y = z_tgt.reshape(z_tgt.shape[0], -1).double()
    check_samples(x, "source")
    check_samples(y, "target")
    if x.shape[1] != y.shape[1]:
        raise ValueError(
            f"moments needs latents of equal size, got {x.shape[1]} and {y.shape[1]} values"
        )
    mu_s, mu_t = x.mean(0), y.mean(0)
    c_s = torch.cov((x - mu_s).T)
    c_t = torch.cov((y - mu_t).T)
    c_s = c_s + eps * c_s.diagonal().mean() * torch.eye(c_s.shape[0], dtype=c_s.dtype)
    root = _sqrtm(c_s)
    w, u = torch.linalg.eigh(c_s)
    inv_root = (u * w.clamp(min=torch.finfo(w.dtype).tiny).rsqrt()) @ u.T
    a = inv_root @ _sqrtm(root @ c_t @ root) @ inv_root
    a = (a + a.T) / 2  # symmetric up to rounding
    return a, mu_t - a @ mu_s


def fit_affine(
    z_src: torch.Tensor, z_tgt: torch.Tensor, ridge: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Least squares ``min ||Z_src A^T + 1 b - Z_tgt||_F^2 + ridge ||A||_F^2`` (the bias is not
    penalised), on flattened latents. Returns ``A`` (k, n) and ``b`` (k,).

    With ``m < n + 1`` pairs the problem is underdetermined: it warns, and needs ``ridge > 0``.
    """
    if ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    x = z_src.reshape(z_src.shape[0], -1).double()
    y = z_tgt.reshape(z_tgt.shape[0], -1).double()
    check_pairs(x, y)
    m, n = x.shape
    if m < n + 1:
        warnings.warn(
            f"underdetermined affine fit: {m} pairs for {n + 1} unknowns per output", stacklevel=2
        )
        if ridge == 0:
            raise ValueError(
                f"{m} pairs cannot determine an affine map of {n} inputs "
                f"(needs >= {n + 1}); pass ridge > 0"
            )
    x_mean, y_mean = x.mean(0), y.mean(0)
    xc, yc = x - x_mean, y - y_mean
    if ridge == 0:
        w = torch.linalg.lstsq(xc, yc, driver="gelsd").solution  # (n, k)
    else:
        gram = xc.T @ xc + ridge * torch.eye(n, dtype=x.dtype)
        w = torch.linalg.solve(gram, xc.T @ yc)
    a = w.T.contiguous()
    b = y_mean - x_mean @ w
    return a, b


def apply_affine(z: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``z A^T + b`` on flattened latents ``z`` (N, n) -> (N, k)."""
    return (z.to(a.dtype) @ a.T + b).to(z.dtype)


def fit_procrustes(z_src: torch.Tensor, z_tgt: torch.Tensor) -> dict[str, torch.Tensor]:
    """Orthogonal Procrustes after centring and scaling: ``T(z) = s R (z - mu_src) + mu_tgt``
    with ``R`` orthogonal (needs equal flattened sizes). Returns ``mu_src``, ``mu_tgt``,
    ``rotation`` (n, n) and ``scale``."""
    x = z_src.reshape(z_src.shape[0], -1).double()
    y = z_tgt.reshape(z_tgt.shape[0], -1).double()
    check_pairs(x, y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(
            f"procrustes needs latents of equal size, got {x.shape[1]} and {y.shape[1]}"
        )
    mu_x, mu_y = x.mean(0), y.mean(0)
    xc, yc = x - mu_x, y - mu_y
    norm_x, norm_y = xc.norm(), yc.norm()
    if norm_x == 0 or norm_y == 0:
        raise ValueError("procrustes needs latents that vary across pairs")
    u, _, vh = torch.linalg.svd((xc / norm_x).T @ (yc / norm_y), full_matrices=False)
    rotation = (u @ vh).T.contiguous()  # applied as rotation @ (z - mu)
    scale = (norm_y / norm_x).reshape(())
    return {"mu_src": mu_x, "mu_tgt": mu_y, "rotation": rotation, "scale": scale}


def apply_procrustes(z: torch.Tensor, mu_src, mu_tgt, rotation, scale) -> torch.Tensor:
    """``s R (z - mu_src) + mu_tgt`` on flattened latents ``z`` (N, n)."""
    return ((z.to(rotation.dtype) - mu_src) @ rotation.T * scale + mu_tgt).to(z.dtype)


def fit_spatial_affine(
    z_src: torch.Tensor, z_tgt: torch.Tensor, ridge: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """A per-position channel map shared over space (a 1x1 convolution) in closed form.

    ``z_src`` (m, C, H, W), ``z_tgt`` (m, C', H, W): every position of every pair is a sample,
    so it also fits the large detection feature maps. Returns ``weight`` (C', C), ``bias`` (C').
    """
    if z_src.dim() != 4 or z_tgt.dim() != 4 or z_src.shape[2:] != z_tgt.shape[2:]:
        raise ValueError(
            f"spatial_linear needs (m, C, H, W) maps of one spatial size, got "
            f"{tuple(z_src.shape)} and {tuple(z_tgt.shape)}"
        )
    x = z_src.permute(0, 2, 3, 1).reshape(-1, z_src.shape[1])
    y = z_tgt.permute(0, 2, 3, 1).reshape(-1, z_tgt.shape[1])
    return fit_affine(x, y, ridge)


def apply_spatial_affine(z: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    out = torch.einsum("oc,...chw->...ohw", weight.to(z.dtype), z)
    return out + bias.to(z.dtype)[:, None, None]


def categorical_kl(logits_p: torch.Tensor, logits_q: torch.Tensor) -> torch.Tensor:
    """``KL(p || q) = sum_a p(a) (log p(a) - log q(a))`` of categoricals given by logits, over
    the last dimension (one value per leading index)."""
    log_p, log_q = logits_p.log_softmax(-1), logits_q.log_softmax(-1)
    return (log_p.exp() * (log_p - log_q)).sum(-1)


def gaussian_kl(
    loc_p: torch.Tensor, scale_p: torch.Tensor, loc_q: torch.Tensor, scale_q: torch.Tensor
) -> torch.Tensor:
    """``KL(p || q)`` of diagonal Gaussians, summed over the last dimension:
    ``log(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2`` per dimension. A tanh-squashed
    policy has the KL of its Gaussian (the KL is invariant under an invertible map)."""
    var_p, var_q = scale_p.pow(2), scale_q.pow(2)
    kl = (scale_q / scale_p).log() + (var_p + (loc_p - loc_q).pow(2)) / (2 * var_q) - 0.5
    return kl.sum(-1)
