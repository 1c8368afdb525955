"""The paper's models and datasets, defined once.

Datasets are paired: the states of one ``world`` domain rendered for two sides. Side ``a`` is
always rendered in the world's own domain; side ``b`` may use another suite and rendering.

| dataset | world | side a        | side b        | used for                                  |
|---------|-------|---------------|---------------|-------------------------------------------|
| sim     | sim   | suite1 / sim  | suite2 / sim  | m1-m7, every case (the downstream's world) |
| real    | real  | suite2 / real | suite1 / real | m8, m9 (the nuScenes stand-in)            |

Cases pair latents on ``sim``: as in the paper's real -> sim cases, the real-trained encoders
read the same simulated observations as the simulated ones (their built-in camera geometry and
their training palette no longer match: that is the domain shift).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_stitch.layout import dataset_dir

if TYPE_CHECKING:  # a data table: importing it starts neither torch nor the simulator
    from torchrl_stitch.models import PerceptionConfig


@dataclass(frozen=True)
class DatasetSpec:
    name: str
    world: str
    """Domain whose world (traffic, geometry) the states come from; side a's rendering."""
    suite_a: str
    suite_b: str
    rendering_b: str
    scenario: str = "merge"

    def side(self, suite: str, rendering: str) -> str:
        """Which side (``"a"`` or ``"b"``) shows ``suite`` rendered in ``rendering``."""
        if (suite, rendering) == (self.suite_a, self.world):
            return "a"
        if (suite, rendering) == (self.suite_b, self.rendering_b):
            return "b"
        raise ValueError(
            f"dataset {self.name!r} has sides a={self.suite_a}/{self.world} and "
            f"b={self.suite_b}/{self.rendering_b}, not {suite}/{rendering}"
        )

    def env_kwargs(self) -> dict:
        """:func:`~torchrl_stitch.envs.make_env` arguments of the collecting env."""
        return {
            "scenario": self.scenario,
            "suite": self.suite_a,
            "domain": self.world,
            "pair_suite": self.suite_b,
            "pair_domain": self.rendering_b,
        }

    def path(
        self, root: str | Path, preset: str, action: str = "discrete", steps: int | None = None
    ) -> Path:
        return dataset_dir(root, self.name, preset, action, steps)


DATASETS: dict[str, DatasetSpec] = {
    "sim": DatasetSpec("sim", world="sim", suite_a="suite1", suite_b="suite2", rendering_b="sim"),
    "real": DatasetSpec(
        "real", world="real", suite_a="suite2", suite_b="suite1", rendering_b="real"
    ),
}
CASE_DOMAIN = "sim"
"""Where the downstream drives, and so where every case's pairs are observed."""


@dataclass(frozen=True)
class ModelSpec:
    """One of the paper's perception models (Table 3)."""

    name: str
    representation: str
    modality: str
    suite: str
    domain: str
    supervision: str
    seed: int

    @property
    def config(self) -> PerceptionConfig:
        from torchrl_stitch.models import PerceptionConfig

        return PerceptionConfig(
            self.representation, self.suite, self.modality, self.domain, self.supervision
        )

    @property
    def dataset(self) -> DatasetSpec:
        """The dataset it trains on: its own domain's world and rendering."""
        return DATASETS["real" if self.domain == "real" else "sim"]

    @property
    def side(self) -> str:
        return self.dataset.side(self.suite, self.domain)


MODELS: dict[str, ModelSpec] = {
    spec.name: spec
    for spec in (
        ModelSpec("m1", "vae", "fused", "suite1", "sim", "bev", seed=1),
        ModelSpec("m2", "vae", "fused", "suite1", "sim", "bev", seed=2),
        ModelSpec("m3", "ae", "fused", "suite1", "sim", "bev", seed=3),
        ModelSpec("m4", "vae", "camera", "suite1", "sim", "bev", seed=4),
        ModelSpec("m5", "vae", "lidar", "suite1", "sim", "bev", seed=5),
        ModelSpec("m6", "vae", "fused", "suite2", "sim", "bev", seed=6),
        ModelSpec("m7", "cnn_mlp", "fused", "suite2", "sim", "detection", seed=7),
        ModelSpec("m8", "vae", "fused", "suite2", "real", "bev", seed=8),
        ModelSpec("m9", "cnn_mlp", "fused", "suite2", "real", "detection", seed=9),
    )
}
"""The nine perception models, by id (m1 and m2 differ only in their seed)."""


def get_model(name: str) -> ModelSpec:
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; valid models: {list(MODELS)}")
    return MODELS[name]


def get_dataset(name: str) -> DatasetSpec:
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; valid datasets: {list(DATASETS)}")
    return DATASETS[name]


@dataclass(frozen=True)
class CaseSpec:
    """A perception update (the paper's Table 4): ``source`` is the updated encoder, ``target``
    the model whose decoder and downstream stack stay frozen."""

    name: str
    factor: str
    source: str
    target: str

    @property
    def dataset(self) -> DatasetSpec:
        """The paired data: states of the downstream's world seen by both models' suites."""
        return DATASETS[CASE_DOMAIN]

    @property
    def source_side(self) -> str:
        return self.dataset.side(MODELS[self.source].suite, CASE_DOMAIN)

    @property
    def target_side(self) -> str:
        return self.dataset.side(MODELS[self.target].suite, CASE_DOMAIN)


CASES: dict[str, CaseSpec] = {
    spec.name: spec
    for spec in (
        CaseSpec("case1", "initialization", "m2", "m1"),
        CaseSpec("case2", "VAE vs AE", "m3", "m1"),
        CaseSpec("case3", "modality: multi vs camera", "m4", "m1"),
        CaseSpec("case4", "modality: multi vs LiDAR", "m5", "m1"),
        CaseSpec("case5", "sensor setup", "m6", "m1"),
        CaseSpec("case6", "domain real -> sim, BEV", "m8", "m6"),
        CaseSpec("case7", "domain real -> sim, detection", "m9", "m7"),
    )
}
"""The seven stitching cases, by id."""


def get_case(name: str) -> CaseSpec:
    if name not in CASES:
        raise ValueError(f"unknown case {name!r}; valid cases: {list(CASES)}")
    return CASES[name]
