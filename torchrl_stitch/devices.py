"""Which device a trainer runs on, checked once."""

from __future__ import annotations

import torch


def resolve_device(name: str | torch.device) -> torch.device:
    """``cpu``, ``cuda`` or ``cuda:N`` as a device, refusing a GPU this torch cannot use."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"unknown device {name!r}; valid: cpu, cuda, cuda:N") from err
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device {name!r} is not supported; valid: cpu, cuda, cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"device={name} but this torch ({torch.__version__}) sees no CUDA "
                "device: use device=cpu, or install a CUDA build of torch "
                "(make setup TORCH_SPEC=torch)"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(
                f"device={name} but only {torch.cuda.device_count()} CUDA device(s) are visible"
            )
    return device


def peak_cuda_memory_gb() -> float | None:
    """The peak CUDA memory this process allocated, ``None`` without a GPU."""
    return torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available() else None
