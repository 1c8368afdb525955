"""EncoderTransform, tested as TorchRL tests its own transforms."""

from functools import partial

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv, UnsqueezeTransform
from torchrl.envs.utils import check_env_specs

from torchrl_stitch.checkpoints import save_checkpoint
from torchrl_stitch.envs import make_env
from torchrl_stitch.models import BEVFusionEncoder, PerceptionModel
from torchrl_stitch.registry import MODELS
from torchrl_stitch.transforms import EncoderTransform

CONFIG = MODELS["m1"].config
ENV = partial(make_env, suite="suite1", modality="fused", labels=False, seed=0)
FORKED = {"mp_start_method": "fork"}
"""Batched envs here hold the simulator only (the transform runs in this process): workers
forked, not spawned, start without importing torch again. Spawned workers, which pickle the
env factory, are tested in tests/test_envs.py."""


def encoder():
    torch.manual_seed(0)
    return BEVFusionEncoder(CONFIG)


def test_single_env_specs_and_values():
    env = TransformedEnv(ENV(), EncoderTransform.for_perception(encoder()))
    check_env_specs(env)
    td = env.rollout(4, break_when_any_done=False)
    assert td["latent"].shape == (4, *CONFIG.latent_shape)
    assert td["next", "latent"].shape == (4, *CONFIG.latent_shape)
    assert ("sensors", "cameras") in td.keys(True)  # removes nothing unless asked
    ref = encoder().eval()(td["sensors", "cameras"], td["sensors", "lidar"])
    torch.testing.assert_close(td["latent"], ref)
    assert not any(p.requires_grad for p in env.transform.parameters())


def test_del_keys_and_out_key():
    env = TransformedEnv(
        ENV(), EncoderTransform.for_perception(encoder(), out_keys=["z"], del_keys=True)
    )
    check_env_specs(env)
    td = env.reset()
    assert "z" in td.keys() and "sensors" not in td.keys()
    assert "sensors" not in env.observation_spec.keys()


def test_serial_env_inside():
    env = SerialEnv(2, lambda: TransformedEnv(ENV(), EncoderTransform.for_perception(encoder())))
    try:
        check_env_specs(env)
        assert env.rollout(2)["latent"].shape == (2, 2, *CONFIG.latent_shape)
    finally:
        env.close()


def test_parallel_env_outside():
    env = TransformedEnv(ParallelEnv(2, ENV, **FORKED), EncoderTransform.for_perception(encoder()))
    try:
        check_env_specs(env)
        td = env.rollout(2)
        assert td["latent"].shape == (2, 2, *CONFIG.latent_shape)
    finally:
        env.close()


def test_compose():
    t = Compose(
        EncoderTransform.for_perception(encoder()), UnsqueezeTransform(-4, in_keys=["latent"])
    )
    env = TransformedEnv(ENV(), t)
    check_env_specs(env)
    assert env.reset()["latent"].shape == (1, *CONFIG.latent_shape)


def test_replay_buffer_samples_are_encoded():
    data = ENV().rollout(6, break_when_any_done=False).exclude("next")
    rb = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=4)
    rb.append_transform(EncoderTransform.for_perception(encoder()))
    rb.extend(data)
    assert rb.sample()["latent"].shape == (4, *CONFIG.latent_shape)


def test_no_env_any_batch_shape():
    t = EncoderTransform.for_perception(encoder())
    td = ENV().rollout(6, break_when_any_done=False).exclude("next").reshape(2, 3)
    assert t(td.clone())["latent"].shape == (2, 3, *CONFIG.latent_shape)
    single = t(td[0, 0].clone())["latent"]
    torch.testing.assert_close(single, t(td.clone())["latent"][0, 0], rtol=1e-4, atol=1e-5)


def test_paired_sensors_key():
    env = TransformedEnv(
        make_env(pair_suite="suite2", labels=False),
        EncoderTransform.for_perception(encoder(), sensors_key=("pair", "a", "sensors")),
    )
    check_env_specs(env)


def test_from_checkpoint(tmp_path):
    model = PerceptionModel(CONFIG)
    save_checkpoint(
        tmp_path / "model", model.state_dict(), {"kind": "perception", "config": CONFIG.to_dict()}
    )
    t = EncoderTransform.from_checkpoint(tmp_path / "model")
    x = ENV().reset()
    torch.testing.assert_close(
        t(x.clone())["latent"], model.encoder.eval()(x["sensors", "cameras"], x["sensors", "lidar"])
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"suite": "suite2"}, r"trained on suite1/fused and expects .* \(suite2's\)"),
        ({"modality": "camera"}, r"trained on suite1/fused and reads \('sensors', 'lidar'\)"),
    ],
)
def test_mismatched_env_fails_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TransformedEnv(make_env(labels=False, **kwargs), EncoderTransform.for_perception(encoder()))


def test_no_grad_and_device_move():
    t = EncoderTransform.for_perception(encoder()).to("cpu")
    td = t(ENV().reset())
    assert not td["latent"].requires_grad and td["latent"].device.type == "cpu"
    assert isinstance(td, TensorDict)


class TwoInputs(torch.nn.Module):
    """A user's encoder: LiDAR then cameras (the order of ``in_keys``), two outputs."""

    def forward(self, lidar, cameras):
        a, b = lidar.float().mean((-1, -2, -3)), cameras.float().mean((-1, -2, -3, -4))
        return torch.stack([a, b], -1), (a - b).unsqueeze(-1)

    def parameters(self, recurse=True):
        return iter(())


@pytest.mark.parametrize("batched", [None, SerialEnv, ParallelEnv])
def test_any_module_in_keys_order_and_inferred_specs(batched):
    t = EncoderTransform(
        TwoInputs(),
        in_keys=[("sensors", "lidar"), ("sensors", "cameras")],
        out_keys=["pooled", "diff"],
    )
    batched_kwargs = FORKED if batched is ParallelEnv else {}
    env = TransformedEnv(ENV() if batched is None else batched(2, ENV, **batched_kwargs), t)
    try:
        check_env_specs(env)
        td = env.rollout(2)
        assert env.observation_spec["pooled"].shape[-1] == 2
        lidar = td["sensors", "lidar"].float().mean((-1, -2, -3))
        torch.testing.assert_close(td["pooled"][..., 0], lidar)
        torch.testing.assert_close(td["diff"][..., 0], lidar - td["pooled"][..., 1])
    finally:
        env.close()
