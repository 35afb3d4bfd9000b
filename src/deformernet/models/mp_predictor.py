"""Dense manipulation-point predictor: a score for every point of the initial cloud.

The later DeformerNet work (arXiv 2305.04449) replaced the keypoint heuristic by a dense
predictor: condition on the goal, score every point of the initial cloud, grasp the
best-scoring graspable one. Here:

* the shared PointConv encoder runs on the initial and the goal cloud; for the initial cloud
  every layer's output is kept (`PointConvEncoder.layer_outputs`);
* PointNet++-style feature propagation brings those features back to the input points, coarse
  to fine: each finer point interpolates the coarser layer's features with inverse squared
  distance weights over its `interpolation_k` nearest centres (the centres are the encoder's
  own FPS centres, from the geometry it computes), joins its own layer's features (the input
  level: its xyz) and runs a per-point MLP;
* each point's feature is joined with the global goal-minus-initial feature and a per-point MLP
  gives one logit per point ([B, N]); a softmax over the points is the predicted distribution.
  With `arms=2` it gives two ([B, N, 2]): one distribution per grasp point of a two-arm grasp.

`MPPredictor.from_pretrained` rebuilds one from a `train-mp-predictor` folder (the DeformerNet
checkpoint format with `role: mp_predictor`).

No global state. Point-order invariant up to float rounding (the encoder is
exactly invariant; interpolation and GroupNorm sums depend on the order at rounding level).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from deformernet.models.config import MPPredictorConfig
from deformernet.models.deformernet import DEFORMERNET_FORMAT
from deformernet.models.pointconv import CloudGeometry, PointConvEncoder, xavier_init_
from deformernet.models.pretrained import PretrainedModel, register_pretrained

_EPS_SQ = 1e-10
"""added to squared distances (m^2) before inverting: a point on a centre takes its features"""


class _PointwiseMLP(nn.Module):
    """Linear + GroupNorm(1, C) + ReLU per layer on channels-last [B, N, C] features."""

    def __init__(self, widths: Sequence[int]) -> None:
        super().__init__()
        self.linears = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.norms = nn.ModuleList(nn.GroupNorm(1, b) for b in widths[1:])

    def forward(self, x: Tensor) -> Tensor:
        for lin, norm in zip(self.linears, self.norms, strict=True):
            h = lin(x).transpose(1, 2)  # [B, C, N]: GroupNorm over every point and channel
            x = F.relu(F.group_norm(h, 1, norm.weight, norm.bias, norm.eps)).transpose(1, 2)
        return x


def interpolate_features(
    target_xyz: Tensor, source_xyz: Tensor, source_features: Tensor, k: int = 3
) -> Tensor:
    """Features at `target_xyz` [B, N, 3] from `source_features` [B, S, C] at `source_xyz`.

    Inverse squared-distance weights over the min(k, S) nearest sources (PointNet++'s feature
    propagation); one source: every target takes its features.
    """
    b, n, _ = target_xyz.shape
    s = source_xyz.shape[1]
    if s == 1:
        return source_features.expand(b, n, source_features.shape[-1])
    k = min(k, s)
    sq = torch.cdist(
        target_xyz, source_xyz, compute_mode="donot_use_mm_for_euclid_dist"
    ).square()  # [B, N, S]
    d, idx = sq.topk(k, dim=-1, largest=False)  # [B, N, k]
    w = 1.0 / (d + _EPS_SQ)
    w = w / w.sum(-1, keepdim=True)
    bi = torch.arange(b, device=target_xyz.device).view(b, 1, 1)
    return (source_features[bi, idx] * w.unsqueeze(-1).to(source_features.dtype)).sum(2)


@register_pretrained
class MPPredictor(PretrainedModel):
    """(initial cloud, goal cloud) [B, N, 3] in metres -> a logit per initial point [B, N]
    (`arms=2`: two per point, [B, N, 2])."""

    config_class = MPPredictorConfig
    role = "mp_predictor"
    format = DEFORMERNET_FORMAT
    format_version = 1
    description = "a dense manipulation-point predictor (`deformernet train-mp-predictor`)"
    shipped = "mp_predictor"
    cfg: MPPredictorConfig

    def __init__(self, cfg: MPPredictorConfig | None = None) -> None:
        super().__init__(cfg)
        enc = self.cfg.encoder
        self.encoder = PointConvEncoder(enc)
        # Skip widths per level, coarse to fine: layer features, then the input points' xyz.
        layer_widths = [m[-1] for m in enc.mlps]  # output width of every encoder layer
        skips = [*layer_widths[:-1][::-1], 3]
        fp = []
        coarse = layer_widths[-1]
        for widths, skip in zip(self.cfg.fp, skips, strict=True):
            fp.append(_PointwiseMLP((coarse + skip, *widths)))
            coarse = widths[-1]
        self.fp = nn.ModuleList(fp)
        self.head = _PointwiseMLP((coarse + enc.out_dim, *self.cfg.head))
        self.out = nn.Linear((self.cfg.head or (coarse + enc.out_dim,))[-1], self.cfg.arms)
        xavier_init_(self)

    def compute_geometry(self, cloud: Tensor) -> CloudGeometry:
        """Coordinate-only geometry of a cloud batch (what the training cache precomputes)."""
        return self.encoder.compute_geometry(cloud)

    def point_features(
        self, initial: Tensor, geometry: CloudGeometry | None = None
    ) -> tuple[Tensor, Tensor]:
        """(per-point features [B, N, C] of the initial cloud, its global feature [B, C'])."""
        outs = self.encoder.layer_outputs(initial, geometry)
        levels = [(initial, initial), *outs]  # the input points' skip feature is their xyz
        xyz, feat = levels[-1]
        k = self.cfg.interpolation_k
        for mlp, (t_xyz, t_feat) in zip(self.fp, levels[-2::-1], strict=True):
            up = interpolate_features(t_xyz, xyz, feat, k)
            feat = mlp(torch.cat([up, t_feat.to(up.dtype)], dim=-1))
            xyz = t_xyz
        return feat, outs[-1][1].reshape(initial.shape[0], -1)

    def forward(
        self,
        initial: Tensor,
        goal: Tensor,
        initial_geometry: CloudGeometry | None = None,
        goal_geometry: CloudGeometry | None = None,
    ) -> Tensor:
        """Logits [B, N] over the initial cloud's points (softmax over dim 1: the grasp); with
        `arms=2`, [B, N, 2] (a softmax over dim 1 per grasp point)."""
        if initial.dim() != 3 or initial.shape[-1] != 3:
            raise ValueError(f"initial: expected [B, N, 3], got {tuple(initial.shape)}")
        if goal.shape[0] != initial.shape[0] and goal.shape[0] != 1:
            raise ValueError(
                f"goal: batch {goal.shape[0]} does not match the initial clouds' {initial.shape[0]}"
            )
        per_point, initial_global = self.point_features(initial, initial_geometry)
        goal_global = self.encoder(goal, goal_geometry)
        diff = (goal_global - initial_global).unsqueeze(1).expand(-1, per_point.shape[1], -1)
        h = self.head(torch.cat([per_point, diff], dim=-1))
        out = self.out(h)
        return out.squeeze(-1) if self.cfg.arms == 1 else out


__all__ = ["MPPredictor", "interpolate_features"]
