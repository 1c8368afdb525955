"""Linear stitcher fit time against numpy / scikit-learn on the same data, and a conv epoch.

    python benchmarks/stitch_speed.py [--pairs 2048]

Latents shaped like the VAE's (32 x 4 x 4 = 512 values); prints a Markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from sklearn.linear_model import LinearRegression

from torchrl_stitch.models import BEVDecoder
from torchrl_stitch.reporting import markdown_table
from torchrl_stitch.stitching import ConvStitcher, LinearStitcher, SpatialLinearStitcher

SHAPE = (32, 4, 4)


def best_of(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--pairs", type=int, default=2048)
    args = parser.parse_args()
    g = torch.Generator().manual_seed(0)
    z_src = torch.randn(args.pairs, *SHAPE, generator=g)
    z_tgt = (z_src.flatten(1) @ torch.randn(512, 512, generator=g) / 20).view_as(z_src)
    x, y = z_src.flatten(1).double().numpy(), z_tgt.flatten(1).double().numpy()
    ours = LinearStitcher(SHAPE, SHAPE)
    t_ours = best_of(lambda: ours.fit(z_src, z_tgt))
    t_numpy = best_of(lambda: np.linalg.lstsq(np.c_[x, np.ones(len(x))], y, rcond=None))
    t_sklearn = best_of(lambda: LinearRegression().fit(x, y))
    sol = np.linalg.lstsq(np.c_[x, np.ones(len(x))], y, rcond=None)[0]
    rel = np.abs(ours.weight.numpy() - sol[:-1].T).max() / np.abs(sol[:-1]).max()
    t_spatial = best_of(lambda: SpatialLinearStitcher(SHAPE, SHAPE).fit(z_src, z_tgt))
    decoder = BEVDecoder(SHAPE)
    labels = torch.randint(0, 5, (args.pairs, 64, 64), generator=g)

    def loss(dec, z, lab):
        return torch.nn.functional.cross_entropy(dec(z), lab)

    conv = ConvStitcher(SHAPE, SHAPE, epochs=1, batch_size=16)
    t_conv = best_of(
        lambda: conv.fit(
            z_src, z_tgt, decoder=decoder, labels=labels, task_loss=loss, progress=False
        ),
        repeats=1,
    )
    print(
        markdown_table(
            ["fit", f"{args.pairs} pairs, 512 -> 512", "note"],
            [
                [
                    "LinearStitcher (torch lstsq, float64)",
                    f"{1000 * t_ours:.1f} ms",
                    f"max rel. diff to numpy {rel:.1e}",
                ],
                ["numpy.linalg.lstsq + bias column", f"{1000 * t_numpy:.1f} ms", ""],
                ["sklearn LinearRegression", f"{1000 * t_sklearn:.1f} ms", ""],
                ["SpatialLinearStitcher (1x1, closed form)", f"{1000 * t_spatial:.1f} ms", ""],
                [
                    "ConvStitcher, 1 epoch, batch 16, through BEVDecoder",
                    f"{t_conv:.1f} s",
                    f"{(args.pairs + 15) // 16} steps",
                ],
            ],
        )
    )


if __name__ == "__main__":
    main()
