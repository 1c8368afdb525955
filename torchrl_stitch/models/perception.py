"""Perception: a BEV-fusion encoder to a latent ``z``, and the decoders trained through it.

The encoder follows BEVFusion's shape at CPU scale. Each camera image goes through a shared
strided CNN; its features are pooled into an ego-centred BEV grid through the camera's known
geometry (every image cell's ego-frame position comes from the suite, so this "view transform"
needs no learned depth); the LiDAR BEV grid goes through its own CNN; both are concatenated and
fused by a BEV CNN. Suites with different camera counts therefore map to the same latent shape.

Representation models: ``vae`` (latent ``C x 4 x 4``, reparameterised sample in training, mean
at inference, a KL term), ``ae`` (deterministic, same shape), ``cnn_mlp`` (discriminative, a
larger ``C x 16 x 16`` feature map read by a per-cell MLP detection head). Any encoder joins any
decoder of the same latent shape (the paper's "direct connecting").
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from torchrl_stitch.envs import BEV_CLASSES, get_domain, get_suite
from torchrl_stitch.envs.sensors import camera_rig, ego_to_grid

KIND = "perception"
"""``kind`` of a perception checkpoint's JSON."""
REPRESENTATIONS = ("vae", "ae", "cnn_mlp")
DECODER_METRICS = {"bev": "miou", "detection": "map50"}
"""The test metric of each supervision's decoder: BEV segmentation mIoU, box mAP@50."""
SUPERVISIONS = tuple(DECODER_METRICS)
BEV_FEATURE_SIZE = 32
"""Side of the BEV grid the camera and LiDAR features are pooled into."""
CAMERA_STRIDE = 2
DETECTION_CHANNELS = 9
"""Per cell: centre logit, offset (2), log size (2), heading sin/cos (2), velocity (2)."""
VELOCITY_SCALE = 10.0
SENSOR_DIMS = {"cameras": 4, "lidar": 3}
"""Dimensions of one reading: cameras (n, stack, H, W), LiDAR (1, G, G)."""


@dataclass(frozen=True)
class PerceptionConfig:
    """Everything that defines a perception model's architecture and what it reads."""

    representation: str
    """``vae`` | ``ae`` | ``cnn_mlp``."""
    suite: str
    modality: str
    domain: str
    """The rendering domain it was trained on: its camera geometry is built in."""
    supervision: str
    """``bev`` (segmentation decoder) or ``detection`` (box head)."""
    latent_channels: int = 32
    width: int = 32
    """Base channel width of the CNNs."""
    bev_extent_m: float = 27.5
    """Half side of the ego-centred BEV area the encoder covers (as the labels)."""

    def __post_init__(self):
        if self.representation not in REPRESENTATIONS:
            raise ValueError(
                f"unknown representation {self.representation!r}; "
                f"valid representations: {list(REPRESENTATIONS)}"
            )
        if self.supervision not in SUPERVISIONS:
            raise ValueError(
                f"unknown supervision {self.supervision!r}; "
                f"valid supervisions: {list(SUPERVISIONS)}"
            )
        if (self.representation == "cnn_mlp") != (self.supervision == "detection"):
            raise ValueError("cnn_mlp goes with detection supervision, vae/ae with bev")
        get_suite(self.suite).sensor_keys(self.modality)
        get_domain(self.domain)

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        side = 16 if self.representation == "cnn_mlp" else 4
        return (self.latent_channels, side, side)

    @property
    def metric(self) -> str:
        """Its decoder's test metric (:data:`DECODER_METRICS`)."""
        return DECODER_METRICS[self.supervision]

    @property
    def sensor_keys(self) -> tuple[str, ...]:
        return get_suite(self.suite).sensor_keys(self.modality)

    def to_dict(self) -> dict:
        return asdict(self)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(4, cout), nn.SiLU())


class CameraToBEV(nn.Module):
    """Pools per-camera feature maps into the BEV grid through the suite's camera geometry."""

    def __init__(self, config: PerceptionConfig):
        super().__init__()
        suite = get_suite(config.suite)
        points, visible = camera_rig(
            suite, get_domain(config.domain).rendering.camera_range_scale, stride=CAMERA_STRIDE
        )
        rows, cols = ego_to_grid(points, BEV_FEATURE_SIZE, config.bev_extent_m)
        inside = visible & (rows >= 0) & (rows < BEV_FEATURE_SIZE) & (cols >= 0)
        inside &= cols < BEV_FEATURE_SIZE
        cell = np.where(inside, rows * BEV_FEATURE_SIZE + cols, BEV_FEATURE_SIZE**2)
        self.register_buffer("cell", torch.as_tensor(cell, dtype=torch.long), persistent=False)
        counts = torch.bincount(self.cell, minlength=BEV_FEATURE_SIZE**2 + 1)[:-1]
        self.register_buffer("inv_count", 1.0 / counts.clamp(min=1).float(), persistent=False)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``features`` (B, n_cameras, C, h, w) -> BEV (B, C, S, S), mean over image cells."""
        b, _, c = features.shape[:3]
        flat = features.permute(0, 2, 1, 3, 4).reshape(b, c, -1)
        bev = flat.new_zeros(b, c, BEV_FEATURE_SIZE**2 + 1).index_add_(2, self.cell, flat)
        bev = bev[..., :-1] * self.inv_count
        return bev.view(b, c, BEV_FEATURE_SIZE, BEV_FEATURE_SIZE)


class BEVFusionEncoder(nn.Module):
    """Sensors -> latent. ``forward(*sensors)`` takes the tensors of ``config.sensor_keys`` in
    that order (uint8 as the env emits them) and returns the latent: the mean for a VAE in eval
    mode, a reparameterised sample in train mode. :meth:`encode` also returns the KL term."""

    def __init__(self, config: PerceptionConfig):
        super().__init__()
        self.config = config
        suite, w = get_suite(config.suite), config.width
        branches = 0
        if "cameras" in config.sensor_keys:
            self.camera_net = nn.Sequential(
                nn.Conv2d(suite.frame_stack, w // 2, 5, CAMERA_STRIDE, 2),
                nn.SiLU(),
                nn.Conv2d(w // 2, w // 2, 3, 1, 1),
                nn.SiLU(),
            )
            self.camera_to_bev = CameraToBEV(config)
            branches += 1
        if "lidar" in config.sensor_keys:
            self.lidar_net = nn.Sequential(_conv(1, w // 2, stride=2), _conv(w // 2, w // 2))
            branches += 1
        self.fuse = nn.Sequential(
            _conv(branches * (w // 2), w), _conv(w, 2 * w, stride=2), _conv(2 * w, 2 * w)
        )  # (2w, 16, 16)
        c = config.latent_channels
        if config.representation == "cnn_mlp":
            self.head = nn.Conv2d(2 * w, c, 1)
        else:
            out = 2 * c if config.representation == "vae" else c
            self.head = nn.Sequential(_conv(2 * w, 2 * w, stride=2), nn.Conv2d(2 * w, out, 3, 2, 1))

    def _features(self, sensors: tuple[torch.Tensor, ...]) -> torch.Tensor:
        named = dict(zip(self.config.sensor_keys, sensors, strict=True))
        maps = []
        if "cameras" in named:
            cams = named["cameras"].float() / 255.0  # (B, n, k, H, W)
            b, n = cams.shape[:2]
            feats = self.camera_net(cams.flatten(0, 1))
            maps.append(self.camera_to_bev(feats.view(b, n, *feats.shape[1:])))
        if "lidar" in named:
            maps.append(self.lidar_net(named["lidar"].float() / 255.0))
        return self.fuse(torch.cat(maps, 1))

    def encode(self, *sensors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent and KL divergence to N(0, I) per sample (zeros but for a VAE), for inputs
        with any leading batch dimensions."""
        first = self.config.sensor_keys[0]
        batch = sensors[0].shape[: sensors[0].dim() - SENSOR_DIMS[first]]
        flat = tuple(s.reshape(-1, *s.shape[len(batch) :]) for s in sensors)
        out = self.head(self._features(flat))
        if self.config.representation == "vae":
            mu, logvar = out.chunk(2, dim=1)
            logvar = logvar.clamp(-10.0, 10.0)
            kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).flatten(1).mean(1)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu
        else:
            z, kl = out, out.new_zeros(out.shape[0])
        return z.view(*batch, *z.shape[1:]), kl.view(batch)

    def forward(self, *sensors: torch.Tensor) -> torch.Tensor:
        return self.encode(*sensors)[0]


class BEVDecoder(nn.Module):
    """Latent (C, 4, 4) -> BEV segmentation logits (len(BEV_CLASSES), 64, 64)."""

    def __init__(self, latent_shape: tuple[int, int, int], width: int = 32):
        super().__init__()
        if tuple(latent_shape[1:]) != (4, 4):
            raise ValueError(f"BEVDecoder reads a (C, 4, 4) latent, got {tuple(latent_shape)}")
        self.latent_shape = tuple(latent_shape)
        w, c = width, latent_shape[0]

        def up(cin, cout):
            return nn.Sequential(
                nn.ConvTranspose2d(cin, cout, 4, 2, 1), nn.GroupNorm(4, cout), nn.SiLU()
            )

        self.net = nn.Sequential(
            up(c, 2 * w),
            up(2 * w, 2 * w),
            up(2 * w, w),
            up(w, w // 2),
            nn.Conv2d(w // 2, len(BEV_CLASSES), 3, 1, 1),
        )

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        batch = z.shape[:-3]
        out = self.net(z.reshape(-1, *z.shape[-3:]))
        return out.view(*batch, *out.shape[1:])


class DetectionHead(nn.Module):
    """Latent (C, S, S) -> per-cell box predictions (DETECTION_CHANNELS, S, S): a 1x1 MLP."""

    def __init__(self, latent_shape: tuple[int, int, int], width: int = 64):
        super().__init__()
        self.latent_shape = tuple(latent_shape)
        self.net = nn.Sequential(
            nn.Conv2d(latent_shape[0], width, 1),
            nn.SiLU(),
            nn.Conv2d(width, width, 1),
            nn.SiLU(),
            nn.Conv2d(width, DETECTION_CHANNELS, 1),
        )
        nn.init.constant_(self.net[-1].bias[:1], -2.2)  # start with few detections

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        batch = z.shape[:-3]
        out = self.net(z.reshape(-1, *z.shape[-3:]))
        return out.view(*batch, *out.shape[1:])


def detection_targets(
    boxes: torch.Tensor, mask: torch.Tensor, size: int, extent_m: float, sigma_cells: float = 0.8
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centre heat-map (B, S, S), regression targets (B, 8, S, S) and their mask (B, S, S) from
    ego-frame boxes (B, K, 7) as in ``("labels", "boxes")``."""
    b = boxes.shape[0]
    cell_m = 2 * extent_m / size
    heat = boxes.new_zeros(b, size, size)
    reg = boxes.new_zeros(b, DETECTION_CHANNELS - 1, size, size)
    reg_mask = torch.zeros(b, size, size, dtype=torch.bool, device=boxes.device)
    # continuous grid coordinates of the box centres (row along -x, column along +y)
    u = (extent_m - boxes[..., 0]) / cell_m
    v = (boxes[..., 1] + extent_m) / cell_m
    inside = mask & (u >= 0) & (u < size) & (v >= 0) & (v < size)
    centres = torch.arange(size, device=boxes.device, dtype=boxes.dtype) + 0.5
    for i, k in inside.nonzero().tolist():
        g = torch.exp(
            -((centres[:, None] - u[i, k]) ** 2 + (centres[None] - v[i, k]) ** 2)
            / (2 * sigma_cells**2)
        )
        heat[i] = torch.maximum(heat[i], g)
        r, c = int(u[i, k]), int(v[i, k])
        x, y, length, width, heading, vx, vy = boxes[i, k]
        reg[i, :, r, c] = torch.stack(
            [
                u[i, k] - r,
                v[i, k] - c,
                length.log(),
                width.log(),
                heading.sin(),
                heading.cos(),
                vx / VELOCITY_SCALE,
                vy / VELOCITY_SCALE,
            ]
        )
        reg_mask[i, r, c] = True
        heat[i, r, c] = 1.0
    return heat, reg, reg_mask


def detection_loss(
    pred: torch.Tensor, heat: torch.Tensor, reg: torch.Tensor, reg_mask: torch.Tensor
) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss on the heat-map plus L1 on the box regression."""
    logit = pred[:, 0]
    p = logit.sigmoid().clamp(1e-4, 1 - 1e-4)
    pos = heat >= 1.0
    pos_loss = -((1 - p) ** 2 * p.log())[pos].sum()
    neg_loss = -((1 - heat) ** 4 * p**2 * (1 - p).log())[~pos].sum()
    n = pos.sum().clamp(min=1)
    focal = (pos_loss + neg_loss) / n
    m = reg_mask.unsqueeze(1).expand_as(reg)
    l1 = F.l1_loss(pred[:, 1:][m], reg[m], reduction="sum") / n if m.any() else pred.sum() * 0
    return focal + l1


def decode_detections(
    pred: torch.Tensor, extent_m: float, threshold: float = 0.3, max_boxes: int = 16
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per-frame ``(boxes (N, 5) x, y, length, width, heading; scores (N,))`` from head output."""
    size = pred.shape[-1]
    cell_m = 2 * extent_m / size
    heat = pred[:, 0].sigmoid()
    peaks = heat == F.max_pool2d(heat[:, None], 3, 1, 1)[:, 0]
    out = []
    for i in range(pred.shape[0]):
        score = torch.where(peaks[i] & (heat[i] >= threshold), heat[i], torch.zeros_like(heat[i]))
        top = score.flatten().topk(min(max_boxes, score.numel()))
        keep = top.values > 0
        idx, scores = top.indices[keep], top.values[keep]
        r, c = idx // size, idx % size
        reg = pred[i, 1:, r, c]
        u, v = r.float() + reg[0], c.float() + reg[1]
        boxes = torch.stack(
            [
                extent_m - u * cell_m,
                v * cell_m - extent_m,
                reg[2].exp(),
                reg[3].exp(),
                torch.atan2(reg[4], reg[5]),
            ],
            -1,
        )
        out.append((boxes.detach().cpu().numpy(), scores.detach().cpu().numpy()))
    return out


class PerceptionModel(nn.Module):
    """Encoder + decoder of one supervision, trained together."""

    def __init__(self, config: PerceptionConfig):
        super().__init__()
        self.config = config
        self.encoder = BEVFusionEncoder(config)
        self.decoder = (
            BEVDecoder(config.latent_shape, config.width)
            if config.supervision == "bev"
            else DetectionHead(config.latent_shape)
        )


def load_perception(path) -> tuple[PerceptionModel, dict]:
    """A trained perception model (eval mode) and its checkpoint description."""
    from torchrl_stitch.checkpoints import load_checkpoint

    state, meta = load_checkpoint(path, kind=KIND)
    model = PerceptionModel(PerceptionConfig(**meta["config"]))
    model.load_state_dict(state)
    return model.eval(), meta
