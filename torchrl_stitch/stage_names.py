"""The name of every stage of the build graph, defined once: the graph
(:mod:`torchrl_stitch.prerequisites`) names its stages with them and the report
(:mod:`torchrl_stitch.report`) finds each stage's ``metrics.json`` by them.

A name says what the stage is: ``collect/sim``, ``perception/m1``, ``native/m1``, ``encode/case5``,
``stitch/case5/conv``, ``eval/case5/conv``, ``retrain/case5``, ``blind/m1``; a seed other than
0 appends ``/s<seed>``.
"""

from __future__ import annotations

from collections.abc import Sequence

from torchrl_stitch.registry import CASES


def dataset_name(dataset: str, action: str = "discrete", steps: int | None = None) -> str:
    """The stage that collects a registry dataset with the expert acting in ``action``'s space,
    at the preset's size or of ``steps`` rows."""
    name = f"collect/{dataset}" + ("" if steps is None else f"_{steps}steps")
    return name + ("" if action == "discrete" else f"_{action}")


def perception_name(model: str) -> str:
    """The stage that trains a registry perception model."""
    return f"perception/{model}"


def encode_name(update: str) -> str:
    """The stage that encodes an update's pairs with both encoders (its stitchers share it)."""
    return f"encode/{update}"


NO_ACTION = "no action"
"""The method that plugs the updated encoder in as it is (``env.transform=direct``)."""


def seeded(name: str, seed: int) -> str:
    """A stage name for env seed ``seed`` (seed 0 keeps the plain name)."""
    return name if seed == 0 else f"{name}/s{seed}"


def native_name(target: str, seed: int = 0) -> str:
    """The stage that trains the native stack on ``target``'s encoder."""
    return seeded(f"native/{target}", seed)


def blind_name(target: str, seed: int = 0) -> str:
    """The stage that drives ``target``'s native stack on a constant latent."""
    return seeded(f"blind/{target}", seed)


def record_name(target: str, seed: int = 0) -> str:
    """The stage that drives ``target``'s native stack again on video (the side-by-side
    recordings' reference)."""
    return seeded(f"record/{target}", seed)


def stitch_name(case: str, kind: str, seed: int = 0) -> str:
    """The stage that fits (and aligns) a ``kind`` stitcher for ``case`` (on the pairs that
    ``seed`` samples)."""
    return seeded(f"stitch/{case}/{kind}", seed)


def method_stages(
    case: str, stitchers: Sequence[str], baselines: Sequence[str], seed: int = 0
) -> dict:
    """Method -> the stage that drives it, for one case and seed (the native stack under
    ``no shift``)."""
    return {
        "no shift": native_name(CASES[case].target, seed),
        NO_ACTION: seeded(f"eval/{case}/direct", seed),
        **{b: seeded(f"{b}/{case}", seed) for b in baselines},
        **{k: seeded(f"eval/{case}/{k}", seed) for k in stitchers},
    }
