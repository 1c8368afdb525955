"""StitchTransform, tested as TorchRL tests its own transforms."""

from functools import partial

import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_stitch.envs import make_env
from torchrl_stitch.models import BEVFusionEncoder
from torchrl_stitch.registry import MODELS
from torchrl_stitch.stitching import LinearStitcher, save_stitcher
from torchrl_stitch.transforms import EncoderTransform, StitchTransform

CONFIG = MODELS["m1"].config
SHAPE = CONFIG.latent_shape
ENV = partial(make_env, labels=False, seed=0)


def encoder():
    torch.manual_seed(0)
    return BEVFusionEncoder(CONFIG)


def stitcher(target_shape=SHAPE):
    g = torch.Generator().manual_seed(0)
    z_src = torch.randn(600, *SHAPE, generator=g)
    return LinearStitcher(SHAPE, target_shape).fit(
        z_src, torch.randn(600, *target_shape, generator=g)
    )


def pipeline(s=None):
    return Compose(EncoderTransform.for_perception(encoder()), StitchTransform(s or stitcher()))


def test_single_env_replaces_the_latent():
    s = stitcher()
    env = TransformedEnv(ENV(), pipeline(s))
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    raw = encoder().eval()(td["sensors", "cameras"], td["sensors", "lidar"])
    torch.testing.assert_close(td["latent"], s(raw))


def test_out_key_and_other_target_shape():
    env = TransformedEnv(
        ENV(),
        Compose(
            EncoderTransform.for_perception(encoder()),
            StitchTransform(stitcher((16, 4, 4)), out_keys=["z"]),
        ),
    )
    check_env_specs(env)
    td = env.reset()
    assert td["latent"].shape == SHAPE and td["z"].shape == (16, 4, 4)


def test_serial_and_parallel_envs():
    serial = SerialEnv(2, lambda: TransformedEnv(ENV(), pipeline()))
    # (the workers hold the simulator only: forked, they start without importing torch again)
    parallel = TransformedEnv(ParallelEnv(2, ENV, mp_start_method="fork"), pipeline())
    try:
        for env in (serial, parallel):
            check_env_specs(env)
            assert env.rollout(2)["latent"].shape == (2, 2, *SHAPE)
    finally:
        serial.close()
        parallel.close()


def test_replay_buffer_and_no_env():
    data = (
        TransformedEnv(ENV(), EncoderTransform.for_perception(encoder()))
        .rollout(5, break_when_any_done=False)
        .exclude("next")
    )
    s = stitcher()
    rb = ReplayBuffer(storage=LazyTensorStorage(8), batch_size=4)
    rb.append_transform(StitchTransform(s))
    rb.extend(data.clone())
    assert rb.sample()["latent"].shape == (4, *SHAPE)
    t = StitchTransform(s)
    batched = t(data.clone().reshape(5, 1))["latent"]
    torch.testing.assert_close(batched[:, 0], s(data["latent"]))


def test_from_checkpoint(tmp_path):
    s = stitcher()
    save_stitcher(tmp_path / "stitcher", s, case="test")
    t = StitchTransform.from_checkpoint(tmp_path / "stitcher")
    z = torch.randn(3, *SHAPE)
    torch.testing.assert_close(t._apply_transform(z), s(z))


def test_mismatched_latent_fails_at_construction():
    bad = LinearStitcher((16, 4, 4), SHAPE).fit(
        torch.randn(300, 16, 4, 4), torch.randn(300, *SHAPE)
    )
    with pytest.raises(ValueError, match=r"maps \(16, 4, 4\) latents, but 'latent' has shape"):
        TransformedEnv(
            ENV(), Compose(EncoderTransform.for_perception(encoder()), StitchTransform(bad))
        )
    with pytest.raises(ValueError, match="put it after an EncoderTransform"):
        TransformedEnv(ENV(), StitchTransform(stitcher()))
    with pytest.raises(ValueError, match="fitted"):
        StitchTransform(LinearStitcher(SHAPE, SHAPE))
