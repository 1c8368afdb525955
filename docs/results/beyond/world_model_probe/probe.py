"""Probe (not a registered stitcher yet): a dense affine stitcher fitted with no pairs through
the frozen downstream's world model, driven in closed loop.

    python docs/results/beyond/world_model_probe/probe.py <root> <case> <seed> [decoder weight]
        [world model weight]

Reads the long run's root (its encoded pairs, perception models, native stack of ``seed``).
The map starts at ``moments`` (new-side latents against old-side latents of other routes) and
Adam minimises, on the new side's sequences only (the train routes ``unpaired_rows`` gives the
new side; recorded actions and rewards, no old latent of those states):

    ||M(T z_new[..t], a_t) - T z_new[t+1]||^2 / Var(T z_new[t+1])   the world model's surprise
    + 10 * (r_hat(T z_new[..t], a_t) - r_t)^2                        its reward head's error
    + CE(old decoder(T z_new[t]), new decoder's own BEV of z_new[t])  decoder_pseudo's term

then drives the stitched stack on the 100 eval routes (``trainers/sac.py mode=eval``, the
command of the long run's eval stages with ``stitcher_checkpoint``). ``d_A`` (through the
paired test states) is measured, never trained on. Writes the stitcher and its drive under
``<root>/probe/world_model/<name>/``, and here the figures (``<name>.json``) and the drive's
per-route records (``<name>_drive.json``); ``<name>`` is ``<case>_s<seed>``, with
``_decoder<weight>`` or ``_wm<weight>`` where the weight of the decoder term or of the world
model's terms is not 1.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from torchrl_stitch.data.paired import load_dataset
from torchrl_stitch.downstream import context_rows, load_downstream, policy_heads
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.registry import get_case
from torchrl_stitch.stitching import MomentsStitcher, save_stitcher
from torchrl_stitch.training.encoded import load_pairs
from torchrl_stitch.training.stitch import pseudo_labels, split_episodes, unpaired_rows

STEPS, LR, BATCH, REWARD_WEIGHT = 2000, 1e-3, 128, 10.0

root, case, seed = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
DECODER_WEIGHT = float(sys.argv[4]) if len(sys.argv) > 4 else 1.0  # 0: the world model alone
WORLD_MODEL_WEIGHT = float(sys.argv[5]) if len(sys.argv) > 5 else 1.0  # 0: the decoder alone
name = f"{case}_s{seed}" + ("" if DECODER_WEIGHT == 1.0 else f"_decoder{DECODER_WEIGHT:g}")
name += "" if WORLD_MODEL_WEIGHT == 1.0 else f"_wm{WORLD_MODEL_WEIGHT:g}"
spec = get_case(case)
native = spec.target
data = root / "data" / "sim_full"
downstream = load_downstream(root / "sac" / f"{native}_full_train_native_s{seed}" / "downstream")[0]
for module in (downstream.world_model, downstream.acting_policy, downstream.sac_loss):
    module.requires_grad_(False)
config = downstream.config
splits, _ = load_pairs(root / "stitch" / f"{case}_full_encoded" / "pairs", data)
source, _ = load_perception(root / "perception" / f"{spec.source}_full" / "model")
target, target_meta = load_perception(root / "perception" / f"{native}_full" / "model")
target.decoder.requires_grad_(False).eval()
weights = target_meta.get("class_weights")
weights = None if weights is None else torch.tensor(weights)


def sequences(split: str):
    """Recorded actions, rewards, contexts and which rows have a next row in their episode."""
    rows = load_dataset(data, split)
    lengths = split_episodes(data, split)
    starts = torch.tensor([0, *lengths[:-1]]).cumsum(0).tolist()
    index, parts = context_rows(rows["action"].float(), starts, config.context, config.clock_steps)
    has_next = torch.ones(len(rows), dtype=torch.bool)
    has_next[torch.tensor(lengths).cumsum(0) - 1] = False
    rewards = rows["next", "reward"].float().reshape(-1)
    return rows["action"].float(), rewards, index, parts, has_next


def world_model_terms(mapped, seq, rows):
    """The surprise (unexplained share of the next latent) and the reward error on ``rows``,
    and the policy's heads there."""
    actions, rewards, index, parts, _ = seq
    heads = policy_heads(downstream, mapped[index[rows]], parts[index[rows]])
    hidden, predicted = downstream.world_model.dynamics.module(heads["wm_state"], actions[rows])
    reward = downstream.world_model.reward_head.module(hidden).reshape(-1)
    following = mapped[rows + 1].flatten(1)
    error = (predicted.flatten(1) - following).pow(2).sum(1).mean()
    spread = (following - following.mean(0)).pow(2).sum(1).mean()
    return error / spread, (reward - rewards[rows]).pow(2).mean(), heads


train, test = sequences("train"), sequences("test")
new, old, routes = unpaired_rows(data, None, seed)
z_new, z_old = splits["train"]["z_src"], splits["train"]["z_tgt"][old]
shape = tuple(z_new.shape[1:])
stitcher = MomentsStitcher(shape, shape).fit(z_new[new], z_old)
linear = torch.nn.Linear(z_new[0].numel(), z_new[0].numel())
with torch.no_grad():
    linear.weight.copy_(stitcher.weight)
    linear.bias.copy_(stitcher.bias)


def mapped_of(z):
    return linear(z.flatten(1)).view(-1, *shape)


@torch.no_grad()
def measure() -> dict:
    z_src, z_tgt = splits["test"]["z_src"], splits["test"]["z_tgt"]
    rows = torch.nonzero(test[4]).reshape(-1)
    surprise, reward, heads = world_model_terms(mapped_of(z_src), test, rows)
    native_heads = policy_heads(downstream, z_tgt[test[2][rows]], test[3][test[2][rows]])
    d_a = 0.5 * (heads["logits"].softmax(-1) - native_heads["logits"].softmax(-1)).abs().sum(-1)
    return {"surprise": float(surprise), "reward_mse": float(reward), "d_A_test": float(d_a.mean())}


start = measure()
labels = pseudo_labels(source, z_new)["bev"].long()
fit_rows = new[train[4][new]]  # new-side rows whose next row is in their episode
optimiser = torch.optim.Adam(linear.parameters(), lr=LR)
generator = torch.Generator().manual_seed(seed)
tic = time.perf_counter()
for _ in range(STEPS):
    batch = fit_rows[torch.randint(len(fit_rows), (BATCH,), generator=generator)]
    needed = torch.unique(torch.cat([train[2][batch].reshape(-1), batch + 1]))
    mapped = torch.zeros_like(z_new).index_put((needed,), mapped_of(z_new[needed]))
    surprise, reward, _ = world_model_terms(mapped, train, batch)
    decoded = target.decoder(mapped_of(z_new[batch[: BATCH // 2]]))
    task = F.cross_entropy(decoded, labels[batch[: BATCH // 2]], weight=weights)
    loss = WORLD_MODEL_WEIGHT * (surprise + REWARD_WEIGHT * reward) + DECODER_WEIGHT * task
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
fit_s = time.perf_counter() - tic
with torch.no_grad():
    stitcher.weight.copy_(linear.weight)
    stitcher.bias.copy_(linear.bias)
out = root / "probe" / "world_model" / name  # the stitcher and its drive
save_stitcher(out / "stitcher", stitcher, case=case, probe=__doc__.splitlines()[0])
# the command of the long run's stitched evaluations (any one: the preset's overrides), this
# case's models and seed, the probe's stitcher
template = next(root.glob("sac/*_full_eval_stitched_*_moments_s*/stage.json"))
command = json.loads(template.read_text())["command"]
own = ("run_dir=", "stitcher=", "native=", "updated=", "env.seed=")
command = [sys.executable, command[1]] + [a for a in command[2:] if not a.startswith(own)]
command += [f"native={native}", f"updated={spec.source}", f"env.seed={seed}"]
command += [f"stitcher_checkpoint={out / 'stitcher'}", f"run_dir={out / 'eval'}"]
subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
driven = json.loads((out / "eval" / "metrics.json").read_text())
result = {
    "case": case,
    "seed": seed,
    "decoder_weight": DECODER_WEIGHT,
    "world_model_weight": WORLD_MODEL_WEIGHT,
    "start (moments)": start,
    "fitted": measure(),
    "fit_s": fit_s,
    "new_frames": len(new),
    "old_frames": len(old),
    "ds": driven["driving"]["ds"]["mean"],
    "rc": driven["driving"]["rc"]["mean"],
    "d_A": driven["d_A"]["total_variation"],
    "command": " ".join(["python", *sys.argv]),
}
here = Path(__file__).parent
(here / f"{name}.json").write_text(json.dumps(result, indent=1))
shutil.copyfile(out / "eval" / "metrics.json", here / f"{name}_drive.json")  # per-route records
print(json.dumps(result, indent=1))
