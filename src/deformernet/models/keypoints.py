"""Unsupervised keypoints on organized point clouds: a Transporter network (Kulkarni et al. 2019).

The input is the camera's organized cloud, an H x W x 3 image of world coordinates (zero off the
object), turned into 4 channels: normalised xyz and the object mask. Two convolutional encoders
see each image: a feature encoder Phi and a keypoint encoder Psi whose K heatmaps become K
keypoints by a spatial soft-argmax. Training takes a (source, target) pair of views of one
object and *transports* features: inside the Gaussian blobs of the source and target keypoints
the source features are replaced by the target's,

    Phi_hat = (1 - H_s) (1 - H_t) Phi(source) + H_t Phi(target),

and a decoder must rebuild the target image from Phi_hat. Everything that changed between the
two views has to be explained by where the keypoints are, so the keypoints settle on the parts
that move. H_s and H_t are the per-pixel maximum over the K Gaussians (the original applies the
K blobs one after another; the maximum is one vectorised step with the same fixed points).

A keypoint's 3D position is read from the organized cloud at its image position: bilinear over
the surrounding object pixels, or the nearest object pixel when none of the four is on the
object. `organize_cloud` rebuilds an organized image from an unorganized cloud through the
training camera's pinhole model, for clouds read from files.

`KeypointNet` is a `PretrainedModel` (format `deformernet-keypoints`, role `keypoints`):
`KeypointNet.from_pretrained(spec)` / `save_pretrained(dir, info)`; config.json also records
the training camera (`camera_view`), so clouds read from files can be organized.

Pure torch + numpy: no simulator import (docs/design.md 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from deformernet.models.config import KeypointConfig
from deformernet.models.pretrained import PretrainedModel, register_pretrained

# -- organized images (numpy) --------------------------------------------------------------------


def object_mask(organized: np.ndarray) -> np.ndarray:
    """Pixels on the object: the organized cloud stores exact zeros everywhere else."""
    return np.any(organized != 0, axis=-1)


def check_organized(organized: object, name: str = "organized cloud") -> np.ndarray:
    """An (H, W, 3) finite float32 image with at least one object pixel, or a clear ValueError."""
    try:
        arr = np.asarray(organized, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as an array of numbers ({exc})") from exc
    if arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2]) < 1:
        raise ValueError(f"{name}: expected an (H, W, 3) organized cloud, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or infinity (use zeros for pixels off the object)")
    if not object_mask(arr).any():
        raise ValueError(f"{name}: no pixel is on the object (the image is all zeros)")
    return arr


def pool_to_size(organized: np.ndarray, size: int) -> np.ndarray:
    """Area-pool an H x W x 3 organized cloud to size x size (what the dataset stores).

    Same rule as `deformernet.data.trajectories.pool_organized` (kept here so the model needs
    no simulator import): a pooled pixel is on the object when at least half of its block is,
    and its point is the mean of the block's object points.
    """
    h, w, _ = organized.shape
    if h == size and w == size:
        return np.asarray(organized, dtype=np.float32)
    fh, fw = h // size, w // size
    if fh < 1 or fw < 1 or fh * size != h or fw * size != w:
        raise ValueError(
            f"organized cloud {w}x{h}: cannot be pooled to {size}x{size} (needs a multiple)"
        )
    pts = organized.reshape(size, fh, size, fw, 3).astype(np.float64)
    mask = object_mask(organized).reshape(size, fh, size, fw)
    count = mask.sum(axis=(1, 3))
    total = (pts * mask[..., None]).sum(axis=(1, 3))
    on = count * 2 >= fh * fw
    out = np.where(on[..., None], total / np.maximum(count, 1)[..., None], 0.0)
    return out.astype(np.float32)


def keypoint_positions(organized: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """3D points (K, 3) of image positions uv (K, 2) = (column, row), pixel centres at integers.

    Bilinear interpolation over the object pixels among the four neighbours (weights
    renormalised); the nearest object pixel when none of them is on the object.
    """
    org = check_organized(organized)
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
        raise ValueError(f"uv: expected finite (K, 2) image positions, got shape {uv.shape}")
    h, w, _ = org.shape
    mask = object_mask(org)
    u = np.clip(uv[:, 0], 0, w - 1)
    v = np.clip(uv[:, 1], 0, h - 1)
    u0 = np.clip(np.floor(u).astype(np.int64), 0, max(w - 2, 0))
    v0 = np.clip(np.floor(v).astype(np.int64), 0, max(h - 2, 0))
    fu, fv = u - u0, v - v0
    out = np.zeros((len(uv), 3))
    wsum = np.zeros(len(uv))
    corners = (
        (0, 0, (1 - fu) * (1 - fv)),
        (1, 0, fu * (1 - fv)),
        (0, 1, (1 - fu) * fv),
        (1, 1, fu * fv),
    )
    for du, dv, wt in corners:
        uu, vv = np.minimum(u0 + du, w - 1), np.minimum(v0 + dv, h - 1)
        ok = mask[vv, uu]
        wt = np.where(ok, wt, 0.0)
        out += wt[:, None] * org[vv, uu]
        wsum += wt
    good = wsum > 1e-9
    out[good] /= wsum[good, None]
    if (~good).any():
        rows, cols = np.nonzero(mask)
        for k in np.flatnonzero(~good):
            j = int(np.argmin((cols - u[k]) ** 2 + (rows - v[k]) ** 2))
            out[k] = org[rows[j], cols[j]]
    return out


def sample_at(image: Tensor, uv: Tensor, std_px: float) -> Tensor:
    """Differentiable values [B, K, C] of images [B, S, S, C] (zeros off the object) at image
    positions uv [B, K, 2] (column, row): the object pixels' values under a Gaussian of
    `std_px` pixels around each position, renormalised over the object."""
    if image.dim() != 4 or uv.dim() != 3 or uv.shape[-1] != 2 or uv.shape[0] != image.shape[0]:
        raise ValueError(f"sample_at: image {tuple(image.shape)} and uv {tuple(uv.shape)}")
    b, h, w, _ = image.shape
    mask = (image != 0).any(dim=-1).to(image.dtype)
    rows = torch.arange(h, dtype=image.dtype, device=image.device)
    cols = torch.arange(w, dtype=image.dtype, device=image.device)
    gx = torch.exp(-(cols - uv[..., :1]).square() / (2 * std_px**2))  # [B, K, W]
    gy = torch.exp(-(rows - uv[..., 1:]).square() / (2 * std_px**2))  # [B, K, H]
    weight = gy[..., :, None] * gx[..., None, :] * mask[:, None]
    total = torch.einsum("bkij,bijc->bkc", weight, image)
    return total / weight.sum(dim=(-1, -2))[..., None].clamp_min(1e-8)


@dataclass(frozen=True)
class PinholeView:
    """A look-at pinhole camera (the simulator's convention: z up, image y down)."""

    position: tuple[float, float, float] = (0.24, -0.27, 0.27)
    target: tuple[float, float, float] = (0.0, 0.03, 0.03)
    fovy: float = 55.0
    width: int = 256
    height: int = 256

    def rotation(self) -> np.ndarray:
        """Columns: camera x (right), y (up), z (backwards); as sim.scene.look_at_xyaxes."""
        f = np.asarray(self.target, float) - np.asarray(self.position, float)
        f /= np.linalg.norm(f)
        x = np.cross(f, [0.0, 0.0, 1.0])
        if np.linalg.norm(x) < 1e-9:
            x = np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(-f, x)
        return np.stack([x, y, np.cross(x, y)], axis=1)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(uv (N, 2) in pixel units with pixel i covering [i, i + 1), depth (N,) in metres)."""
        local = (np.asarray(points, dtype=np.float64) - np.asarray(self.position)) @ self.rotation()
        f = 0.5 * self.height / np.tan(np.deg2rad(self.fovy) / 2)
        depth = -local[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = f * local[:, 0] / depth + self.width / 2
            v = -f * local[:, 1] / depth + self.height / 2
        return np.stack([u, v], axis=1), depth


def organize_cloud(
    points: np.ndarray,
    view: PinholeView,
    size: int = 64,
    depth_tolerance: float = 0.005,
    fill_iterations: int = 2,
) -> np.ndarray:
    """An organized size x size x 3 image of an unorganized world-frame cloud, seen by `view`.

    Each pixel holds the mean of its points within `depth_tolerance` of the nearest one (a
    z-buffer); then `fill_iterations` passes fill empty pixels that have at least 5 object
    pixels among their 8 neighbours (their mean), closing the holes a sparse cloud leaves.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"cloud: expected a non-empty (N, 3) array, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("cloud: contains NaN or infinity")
    uv, depth = view.project(pts)
    px = np.floor(uv[:, 0] * size / view.width).astype(np.int64)
    py = np.floor(uv[:, 1] * size / view.height).astype(np.int64)
    ok = (depth > 0) & (px >= 0) & (px < size) & (py >= 0) & (py < size)
    if not ok.any():
        raise ValueError("cloud: no point falls inside the camera's image; check the view")
    flat = py[ok] * size + px[ok]
    d, p = depth[ok], pts[ok]
    nearest = np.full(size * size, np.inf)
    np.minimum.at(nearest, flat, d)
    keep = d <= nearest[flat] + depth_tolerance
    total = np.zeros((size * size, 3))
    count = np.zeros(size * size)
    np.add.at(total, flat[keep], p[keep])
    np.add.at(count, flat[keep], 1.0)
    img = np.zeros((size * size, 3))
    has = count > 0
    img[has] = total[has] / count[has, None]
    img = img.reshape(size, size, 3)
    mask = has.reshape(size, size)
    for _ in range(fill_iterations):
        pad_m = np.pad(mask, 1)
        pad_p = np.pad(img, ((1, 1), (1, 1), (0, 0)))
        n = np.zeros((size, size))
        s = np.zeros((size, size, 3))
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy == 0 and dx == 0:
                    continue
                m = pad_m[1 + dy : 1 + dy + size, 1 + dx : 1 + dx + size]
                n += m
                s += pad_p[1 + dy : 1 + dy + size, 1 + dx : 1 + dx + size] * m[..., None]
        new = ~mask & (n >= 5)
        if not new.any():
            break
        img[new] = s[new] / n[new, None]
        mask = mask | new
    return img.astype(np.float32)


# -- the network -------------------------------------------------------------------------------


def _conv(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2),
        nn.GroupNorm(min(8, cout), cout),
        nn.ReLU(inplace=True),
    )


class _Encoder(nn.Module):
    """Transporter-style conv stack: full-resolution stage, then one stride-2 stage per width."""

    def __init__(self, in_ch: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = [_conv(in_ch, widths[0], 7), _conv(widths[0], widths[0])]
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            layers += [_conv(a, b, 3, 2), _conv(b, b)]
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class _Decoder(nn.Module):
    def __init__(self, out_ch: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        rev = widths[::-1]
        self.blocks = nn.ModuleList()
        self.first = _conv(rev[0], rev[0])
        for a, b in zip(rev[:-1], rev[1:], strict=True):
            self.blocks.append(nn.Sequential(_conv(a, b), _conv(b, b)))
        self.out = nn.Conv2d(rev[-1], out_ch, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = self.first(x)
        for block in self.blocks:
            x = block(F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False))
        return self.out(x)


@dataclass
class TransportOutput:
    """What one (source, target) pass produced; `loss` is the reconstruction MSE."""

    loss: Tensor
    reconstruction: Tensor
    target_input: Tensor
    source_keypoints: Tensor
    target_keypoints: Tensor
    extras: dict[str, Tensor] = field(default_factory=dict)


@register_pretrained
class KeypointNet(PretrainedModel):
    """Transporter on organized clouds [B, H, W, 3] (metres, zero off the object)."""

    config_class = KeypointConfig
    role = "keypoints"
    format = "deformernet-keypoints"
    format_version = 1
    description = "a keypoint network (`deformernet train-keypoints`)"
    shipped = "keypoints"
    cfg: KeypointConfig
    IN_CHANNELS = 4

    def __init__(self, cfg: KeypointConfig | None = None) -> None:
        super().__init__(cfg)
        w = tuple(self.cfg.widths)
        self.feature_encoder = _Encoder(self.IN_CHANNELS, w)
        self.keypoint_encoder = _Encoder(self.IN_CHANNELS, w)
        self.heatmap_head = nn.Conv2d(w[-1], self.cfg.num_keypoints, 1)
        self.decoder = _Decoder(self.IN_CHANNELS, w)
        n = self.cfg.feature_size
        # Pixel-centre coordinates of the feature grid in [-1, 1] (x across, y down).
        lin = (torch.arange(n, dtype=torch.float32) + 0.5) / n * 2 - 1
        self.register_buffer("grid_x", lin.view(1, 1, 1, n), persistent=False)
        self.register_buffer("grid_y", lin.view(1, 1, n, 1), persistent=False)
        self.register_buffer(
            "center", torch.tensor(self.cfg.center, dtype=torch.float32), persistent=False
        )

    def preprocess(self, organized: Tensor) -> Tensor:
        """[B, S, S, 3] world xyz (zeros off the object) -> [B, 4, S, S] normalised xyz + mask."""
        s = self.cfg.image_size
        if organized.dim() != 4 or tuple(organized.shape[1:]) != (s, s, 3):
            raise ValueError(
                f"organized: expected [B, {s}, {s}, 3], got {tuple(organized.shape)} (pool "
                f"larger images with pool_to_size first)"
            )
        if not torch.isfinite(organized).all():
            raise ValueError("organized: contains NaN or infinity")
        mask = (organized != 0).any(dim=-1, keepdim=True).to(organized.dtype)
        xyz = (organized - self.center.to(organized)) / self.cfg.scale * mask
        return torch.cat([xyz, mask], dim=-1).permute(0, 3, 1, 2).contiguous()

    def heatmap_logits(self, x: Tensor) -> Tensor:
        """[B, K, h, w] keypoint heatmap logits of preprocessed images."""
        return self.heatmap_head(self.keypoint_encoder(x))

    def soft_argmax(self, logits: Tensor) -> Tensor:
        """Expected (x, y) in [-1, 1] of each heatmap's spatial softmax: [B, K, 2]."""
        b, k, h, w = logits.shape
        prob = F.softmax(logits.reshape(b, k, h * w), dim=-1).reshape(b, k, h, w)
        x = (prob * self.grid_x).sum(dim=(2, 3))
        y = (prob * self.grid_y).sum(dim=(2, 3))
        return torch.stack([x, y], dim=-1)

    def gaussian_maps(self, mu: Tensor) -> Tensor:
        """Per-pixel maximum of the K Gaussian blobs at `mu` [B, K, 2]: [B, 1, h, w]."""
        dx = self.grid_x - mu[..., 0, None, None]
        dy = self.grid_y - mu[..., 1, None, None]
        g = torch.exp(-(dx.square() + dy.square()) / (2 * self.cfg.gaussian_std**2))
        return g.amax(dim=1, keepdim=True)

    def to_pixels(self, mu: Tensor) -> Tensor:
        """Normalised keypoints -> image (column, row) in pixels, pixel centres at integers."""
        s = self.cfg.image_size
        return (mu + 1) / 2 * s - 0.5

    def keypoints(self, organized: Tensor) -> Tensor:
        """[B, K, 2] image positions (column, row) of the keypoints of organized clouds."""
        return self.to_pixels(self.soft_argmax(self.heatmap_logits(self.preprocess(organized))))

    def forward(self, source: Tensor, target: Tensor) -> TransportOutput:
        """Transport source features to the target keypoints and reconstruct the target."""
        xs, xt = self.preprocess(source), self.preprocess(target)
        b = xs.shape[0]
        both = torch.cat([xs, xt])
        feats = self.feature_encoder(both)
        mu = self.soft_argmax(self.heatmap_head(self.keypoint_encoder(both)))
        mu_s, mu_t = mu[:b], mu[b:]
        hs, ht = self.gaussian_maps(mu_s), self.gaussian_maps(mu_t)
        phi = (1 - hs) * (1 - ht) * feats[:b] + ht * feats[b:]
        recon = self.decoder(phi)
        loss = F.mse_loss(recon, xt)
        return TransportOutput(loss, recon, xt, self.to_pixels(mu_s), self.to_pixels(mu_t))

    @torch.no_grad()
    def detect(self, organized: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One organized cloud (any multiple of image_size) -> (uv (K, 2), xyz (K, 3))."""
        org = pool_to_size(check_organized(organized), self.cfg.image_size)
        org = check_organized(org, "organized cloud (pooled)")
        was = self.training
        self.eval()
        dev = next(self.parameters()).device
        uv = self.keypoints(torch.from_numpy(org).unsqueeze(0).to(dev))[0].double().cpu().numpy()
        self.train(was)
        if not np.isfinite(uv).all():
            raise FloatingPointError("keypoint network produced non-finite keypoints")
        return uv, keypoint_positions(org, uv)


def normalisation_from_images(images: np.ndarray) -> tuple[tuple[float, float, float], float]:
    """(center, scale) of the object pixels of [N, H, W, 3] images: mean and largest std."""
    imgs = np.asarray(images, dtype=np.float64)
    pts = imgs[object_mask(imgs)]
    if len(pts) == 0:
        raise ValueError("normalisation: the images hold no object pixel")
    center = pts.mean(axis=0)
    scale = float(max(pts.std(axis=0).max(), 1e-3))
    return (float(center[0]), float(center[1]), float(center[2])), scale


# -- checkpoint folders --------------------------------------------------------------------------


def camera_view(config: dict[str, Any]) -> PinholeView | None:
    """The training camera recorded in a keypoint checkpoint's config.json (None if absent)."""
    cam = config.get("camera")
    if not isinstance(cam, dict):
        return None
    keys = ("position", "target", "fovy", "width", "height")
    return PinholeView(**{k: (tuple(cam[k]) if k in keys[:2] else cam[k]) for k in keys})


__all__ = [
    "KeypointNet",
    "PinholeView",
    "TransportOutput",
    "camera_view",
    "check_organized",
    "keypoint_positions",
    "normalisation_from_images",
    "object_mask",
    "organize_cloud",
    "pool_to_size",
    "sample_at",
]
