"""Perception models: shapes for every preset, frozen inference, direct connecting, heads."""

import numpy as np
import pytest
import torch

from torchrl_stitch.envs import BEV_CLASSES, make_env
from torchrl_stitch.models import (
    BEVDecoder,
    BEVFusionEncoder,
    DetectionHead,
    PerceptionConfig,
    decode_detections,
    detection_targets,
)
from torchrl_stitch.registry import MODELS


@pytest.fixture(scope="module")
def readings():
    out = {}
    for suite in ("suite1", "suite2"):
        td = make_env(suite=suite, labels=True, seed=0).rollout(3, break_when_any_done=False)
        out[suite] = td
    return out


@pytest.mark.parametrize("name", list(MODELS))
def test_every_preset_encodes_to_its_latent_shape(name, readings):
    config = MODELS[name].config
    torch.manual_seed(0)
    encoder = BEVFusionEncoder(config).eval()
    td = readings[config.suite]
    z = encoder(*[td["sensors", k] for k in config.sensor_keys])
    assert z.shape == (3, *config.latent_shape)
    one = encoder(*[td["sensors", k][0] for k in config.sensor_keys])  # no batch dimension
    torch.testing.assert_close(one, z[0], rtol=1e-4, atol=1e-5)


def test_suites_share_the_latent_shape():
    shapes = {MODELS[m].config.latent_shape for m in ("m1", "m4", "m5", "m6", "m8")}
    assert shapes == {(32, 4, 4)}
    assert MODELS["m7"].config.latent_shape == MODELS["m9"].config.latent_shape == (32, 16, 16)


def test_vae_samples_in_training_and_returns_its_mean_in_eval(readings):
    config = MODELS["m1"].config
    encoder = BEVFusionEncoder(config)
    inputs = [readings["suite1"]["sensors", k] for k in config.sensor_keys]
    encoder.train()
    a, kl = encoder.encode(*inputs)
    b, _ = encoder.encode(*inputs)
    assert not torch.equal(a, b) and (kl > 0).all()
    encoder.eval()
    assert torch.equal(encoder(*inputs), encoder(*inputs))


def test_direct_connecting_any_encoder_to_a_decoder_of_its_shape(readings):
    decoder = BEVDecoder(MODELS["m1"].config.latent_shape)
    for name in ("m2", "m3", "m6"):
        config = MODELS[name].config
        z = BEVFusionEncoder(config).eval()(
            *[readings[config.suite]["sensors", k] for k in config.sensor_keys]
        )
        assert decoder(z).shape == (3, len(BEV_CLASSES), 64, 64)
    with pytest.raises(ValueError, match=r"\(C, 4, 4\) latent"):
        BEVDecoder(MODELS["m7"].config.latent_shape)


def test_detection_targets_decode_back_to_the_boxes():
    boxes = torch.tensor(
        [
            [
                [10.0, 4.0, 5.0, 2.0, 0.1, 3.0, 0.0],
                [-12.0, -3.5, 5.6, 2.2, -0.2, 0.0, 1.0],
                [40.0, 0.0, 5.0, 2.0, 0.0, 0.0, 0.0],
            ]
        ]
    )  # the last lies outside
    mask = torch.tensor([[True, True, True]])
    heat, reg, reg_mask = detection_targets(boxes, mask, size=16, extent_m=27.5)
    assert int(reg_mask.sum()) == 2
    perfect = torch.cat([torch.where(heat >= 1, 10.0, -10.0)[:, None], reg], 1)
    ((decoded, scores),) = decode_detections(perfect, extent_m=27.5)
    order = np.argsort(decoded[:, 0])
    np.testing.assert_allclose(decoded[order], boxes[0, [1, 0], :5].numpy(), atol=1e-4)
    assert (scores > 0.99).all()
    assert DetectionHead((32, 16, 16))(torch.zeros(2, 32, 16, 16)).shape == (2, 9, 16, 16)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"representation": "gan"}, "valid representations"),
        ({"supervision": "depth"}, "valid supervisions"),
        ({"representation": "cnn_mlp"}, "cnn_mlp goes with detection"),
        ({"suite": "suite7"}, "valid suites"),
        ({"modality": "sonar"}, "valid modalities"),
    ],
)
def test_bad_configs(kwargs, match):
    base = dict(
        representation="vae", suite="suite1", modality="fused", domain="sim", supervision="bev"
    )
    with pytest.raises(ValueError, match=match):
        PerceptionConfig(**{**base, **kwargs})
