"""A perception update, named by registry ids or by checkpoints: which encoder replaces which,
and which paired dataset shows both.

The paper's seven cases (:data:`~torchrl_stitch.registry.CASES`) are updates between registry
models; :func:`resolve_update` also takes a user's own perception checkpoint on either side::

    update = resolve_update("runs/perception/my_encoder/model", "m1")
    update.source_side, update.target_side   # the dataset sides each encoder reads

An update pairs latents on the downstream's world (:data:`~torchrl_stitch.registry.CASE_DOMAIN`)
by default, as every case does; a checkpoint whose sensor suite no side of that dataset shows
is refused, naming the suites and domains it would need.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_stitch.checkpoints import read_description
from torchrl_stitch.layout import perception_dir
from torchrl_stitch.registry import CASE_DOMAIN, CASES, DATASETS, MODELS, DatasetSpec


@dataclass(frozen=True)
class PerceptionRef:
    """A perception model: a registry id (its checkpoint is the preset's run) or a checkpoint
    path (a user's model, outside the registry)."""

    label: str
    """What names it in folders and tables: the id, or ``<folder>_<name>`` of a checkpoint."""
    suite: str
    """The sensor suite it reads (from the registry, or the checkpoint's description)."""
    model: str | None = None
    """The registry id (``None`` for a user's checkpoint)."""
    path: Path | None = None
    """The checkpoint (``None`` for a registry id: the preset decides which run)."""

    def checkpoint(self, perception_root: str | Path, preset: str) -> Path:
        if self.path is not None:
            return self.path
        return perception_dir(perception_root, self.model, preset) / "model"


def is_checkpoint_ref(ref: str) -> bool:
    """A reference is a checkpoint path when it is not a registry id."""
    return str(ref) not in MODELS


def perception_ref(ref: str) -> PerceptionRef:
    """A registry id (``m1`` ... ``m9``) or the path of a perception checkpoint (with or without
    ``.safetensors``); anything else is refused, naming what is allowed."""
    ref = str(ref)
    if ref in MODELS:
        return PerceptionRef(ref, MODELS[ref].suite, model=ref)
    path = Path(ref)
    if path.suffix in (".safetensors", ".json"):
        path = path.with_suffix("")
    try:
        meta = read_description(path, kind="perception")
    except FileNotFoundError:
        raise ValueError(
            f"{ref!r} is neither a registry model ({', '.join(MODELS)}) nor a perception "
            f"checkpoint (no {path}.json)"
        ) from None
    label = f"{path.parent.name}_{path.name}" if path.parent.name else path.name
    return PerceptionRef(label, meta["config"]["suite"], path=path)


@dataclass(frozen=True)
class Update:
    """The encoder ``source`` replaces ``target``, whose decoder and downstream stay frozen;
    their latents are paired on ``dataset``. Reads like a :class:`~torchrl_stitch.registry.
    CaseSpec` (``name``, ``factor``, ``source``, ``target``, the sides)."""

    name: str
    """The case id, or ``<source>_to_<target>`` for an update outside the registry."""
    factor: str
    source_ref: PerceptionRef
    target_ref: PerceptionRef
    dataset: DatasetSpec

    @property
    def source(self) -> str:
        return self.source_ref.label

    @property
    def target(self) -> str:
        return self.target_ref.label

    @property
    def source_side(self) -> str:
        return _side(self.dataset, self.source_ref)

    @property
    def target_side(self) -> str:
        return _side(self.dataset, self.target_ref)


def _side(dataset: DatasetSpec, ref: PerceptionRef) -> str:
    try:
        return dataset.side(ref.suite, dataset.world)
    except ValueError:
        shown = [
            f"{name}: {d.suite_a}/{d.world} and {d.suite_b}/{d.rendering_b}"
            for name, d in DATASETS.items()
        ]
        raise ValueError(
            f"no side of dataset {dataset.name!r} shows {ref.label}'s suite {ref.suite!r} "
            f"in the {dataset.world!r} domain the update is paired on; pairing it needs a "
            f"dataset with {ref.suite}/{dataset.world} on one side (datasets: "
            f"{'; '.join(shown)})"
        ) from None


def resolve_update(source: str, target: str, dataset: str = CASE_DOMAIN) -> Update:
    """The update from ``source`` to ``target`` (registry ids or checkpoint paths), paired on
    ``dataset``; between registry models it is the case of that pair when there is one
    (``m2 -> m1`` is ``case1``). Both sides must be shown by the dataset."""
    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; valid datasets: {list(DATASETS)}")
    src, tgt = perception_ref(source), perception_ref(target)
    name, factor = f"{src.label}_to_{tgt.label}", "user update"
    for case in CASES.values():
        if (case.source, case.target) == (src.model, tgt.model) and dataset == CASE_DOMAIN:
            name, factor = case.name, case.factor
    update = Update(name, factor, src, tgt, DATASETS[dataset])
    update.source_side, update.target_side  # noqa: B018 - refuse a pair no side shows, now
    return update


def update_of(case: str, source: str | None = None, target: str | None = None) -> Update:
    """The update ``source`` -> ``target``, each defaulting to ``case``'s."""
    spec = CASES.get(case)
    if spec is None:
        raise ValueError(f"unknown case {case!r}; valid cases: {list(CASES)}")
    return resolve_update(source or spec.source, target or spec.target)


def update_name(case: str, source: str | None = None, target: str | None = None) -> str:
    """The name of the update ``source`` -> ``target``, each defaulting to ``case``'s."""
    return update_of(case, source, target).name


def case_update(case: str) -> Update:
    """A registry case as an :class:`Update`."""
    spec = CASES.get(case)
    if spec is None:
        raise ValueError(f"unknown case {case!r}; valid cases: {list(CASES)}")
    return resolve_update(spec.source, spec.target)
