"""The registry: every model trains on a side it exists on, every case pairs valid sides."""

import pytest

from torchrl_stitch.registry import CASES, DATASETS, MODELS, get_case, get_dataset, get_model


def test_models_and_cases_resolve_their_sides():
    for spec in MODELS.values():
        dataset = spec.dataset
        suite = dataset.suite_a if spec.side == "a" else dataset.suite_b
        assert suite == spec.suite
    for case in CASES.values():
        assert case.dataset.name == "sim"  # the downstream's world
        assert MODELS[case.source].config.latent_shape == MODELS[case.target].config.latent_shape
    assert CASES["case6"].source_side == CASES["case6"].target_side == "b"  # suite2, sim pixels


def test_side_lookup_names_the_sides():
    with pytest.raises(ValueError, match=r"sides a=suite1/sim and b=suite2/sim, not suite1/real"):
        DATASETS["sim"].side("suite1", "real")


@pytest.mark.parametrize(
    "getter, name", [(get_model, "m10"), (get_case, "case8"), (get_dataset, "carla")]
)
def test_unknown_names(getter, name):
    with pytest.raises(ValueError, match="valid"):
        getter(name)
