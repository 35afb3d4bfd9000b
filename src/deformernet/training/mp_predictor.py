"""`deformernet train-mp-predictor`: a dense score over the initial cloud, given the goal.

    deformernet train-mp-predictor --data DATA --out RUN [--epochs 60] [--sigma 0.01]

The network is `models.mp_predictor.MPPredictor` (shared PointConv encoder on both clouds,
feature propagation to the initial cloud's points, one logit per point). The examples are the
regressor's (`training.mp_regressor.ManipulationPointPairs`, split by pair): the initial cloud
is the first checkpoint of a pair's first trajectory, every later checkpoint is a goal, the
label is the pair's `grasp/manipulation_point`.

Target: a soft distribution over the initial cloud's points, softmax_i(-d_i^2 / (2 sigma^2)),
d_i the distance of point i to the label. Loss: the cross-entropy between it and the predicted
softmax over the points. Its floor is the target's entropy, so the log also reports
`kl` = cross-entropy - entropy (0 for a perfect fit; same gradient). Validation: the mean
distance (mm) of the arg-max point to the label, against a uniformly random point of the same
cloud (its expected distance) and the nearest cloud point (the floor).

Two arms (`--model.arms 2`, on data from `generate --arms 2`): two logits per point, one
distribution for each of the pair's grasp points. The arms' order in the data follows which
instrument reached which point, so the loss does not impose it: it is the better of the two
assignments of the channels to the two labelled points (the mean cross-entropy per point),
and validation scores the two arg-max points under the better assignment too. `--init` with a
one-arm predictor copies its scoring layer into both channels; a two-arm predictor given to
`--init` fine-tunes as a two-arm one, `--model.arms` or not.

Output: `best/`, `last/` (checkpoint folders with `role: mp_predictor` in config.json),
`metrics.csv`, `resolved_config.json`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from deformernet.config import to_dict
from deformernet.models.config import MPPredictorConfig
from deformernet.models.deformernet import DEFORMERNET_ROLES, DeformerNet
from deformernet.models.mp_predictor import MPPredictor
from deformernet.models.pretrained import PretrainedModel
from deformernet.training.config import MPPredictorTrainConfig
from deformernet.training.loop import TrainTask, run_task
from deformernet.training.mp_regressor import open_mp_datasets

CSV_FIELDS = (
    "epoch",
    "lr",
    "train_ce",
    "train_kl",
    "val_ce",
    "val_kl",
    "val_argmax_error_mm",
    "val_random_baseline_mm",
    "val_nearest_point_mm",
    "epoch_time_s",
)


def soft_target(cloud: Tensor, point: Tensor, sigma: float) -> Tensor:
    """[B, N] distribution over the points of `cloud` [B, N, 3]: softmax(-d^2 / (2 sigma^2)).

    d is each point's distance to `point` [B, 3] (metres); computed in float64.
    """
    if not sigma > 0:
        raise ValueError(f"sigma: must be positive, got {sigma}")
    sq = (cloud.double() - point.double().unsqueeze(1)).square().sum(-1)
    return torch.softmax(-sq / (2.0 * sigma * sigma), dim=-1).to(cloud.dtype)


def soft_cross_entropy(logits: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Per-example (cross-entropy, KL = cross-entropy - entropy(target)), both [B]."""
    target = target.to(torch.float32)
    ce = -(target * torch.log_softmax(logits.float(), dim=-1)).sum(-1)
    entropy = -torch.special.xlogy(target, target).sum(-1)
    return ce, ce - entropy


def _label_points(batch: dict[str, Any]) -> Tensor:
    """The labelled manipulation points [B, 3] (two-arm items: [B, 2, 3]): the items carry
    point - centroid(initial)."""
    centroid = batch["cloud"].double().mean(dim=1)
    dx = batch["dx"].double()
    return centroid + dx if dx.dim() == 2 else centroid.unsqueeze(1) + dx


def predictor_loss(
    logits: Tensor, cloud: Tensor, points: Tensor, sigma: float
) -> tuple[Tensor, Tensor]:
    """Per-example (cross-entropy, KL), both [B]: one point (`logits` [B, N], `points` [B, 3]),
    or a two-arm pair (`logits` [B, N, 2], `points` [B, 2, 3]) under the better assignment of
    the two channels to the two points, averaged over the two."""
    if logits.dim() == 2:
        return soft_cross_entropy(logits, soft_target(cloud, points, sigma))
    targets = [soft_target(cloud, points[:, k], sigma) for k in range(2)]
    ce = [[soft_cross_entropy(logits[..., c], targets[k]) for k in range(2)] for c in range(2)]
    straight_ce, straight_kl = (ce[0][0][i] + ce[1][1][i] for i in range(2))
    swapped_ce, swapped_kl = (ce[0][1][i] + ce[1][0][i] for i in range(2))
    swap = swapped_ce < straight_ce
    return (
        torch.where(swap, swapped_ce, straight_ce) / 2,
        torch.where(swap, swapped_kl, straight_kl) / 2,
    )


def argmax_errors(logits: Tensor, cloud: Tensor, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-example distances (m, [B]) to the label of the arg-max point, of a uniformly random
    point (its expectation) and of the nearest point; for a two-arm pair each is the mean
    over the two points, the arg-max points under their better assignment."""
    pts = points if points.dim() == 3 else points.unsqueeze(1)
    out = logits if logits.dim() == 3 else logits.unsqueeze(-1)
    dist = (cloud.double().unsqueeze(1) - pts.unsqueeze(2)).norm(dim=-1)  # [B, K, N]
    best = out.argmax(dim=1)  # [B, C]
    picked = torch.gather(dist, 2, best.unsqueeze(1).expand(-1, dist.shape[1], -1))  # [B, K, C]
    if pts.shape[1] == 1:
        arg = picked[:, 0, 0]
    else:
        arg = torch.minimum(picked[:, 0, 0] + picked[:, 1, 1], picked[:, 0, 1] + picked[:, 1, 0])
        arg = arg / 2
    return arg, dist.mean(dim=2).mean(dim=1), dist.min(dim=2).values.mean(dim=1)


@torch.no_grad()
def _validate(
    model: MPPredictor, loader: DataLoader, sigma: float, device: torch.device
) -> dict[str, float]:
    """Loss, and the mean distance (mm) to the label of the arg-max / a random / the nearest
    point of each initial cloud (`argmax_errors`)."""
    model.eval()
    ce_sum, kl_sum, arg, rnd, near, n = 0.0, 0.0, 0.0, 0.0, 0.0, 0
    for batch in loader:
        b = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in batch.items()}
        logits = model(b["cloud"], b["goal"], b.get("cloud_geometry"), b.get("goal_geometry"))
        truth = _label_points(b)
        ce, kl = predictor_loss(logits, b["cloud"], truth, sigma)
        a, r, m = argmax_errors(logits, b["cloud"], truth)
        arg += float(a.sum())
        rnd += float(r.sum())
        near += float(m.sum())
        ce_sum += float(ce.sum())
        kl_sum += float(kl.sum())
        n += len(ce)
    model.train()
    if n == 0:
        return {}
    return {
        "val_ce": ce_sum / n,
        "val_kl": kl_sum / n,
        "val_argmax_error_mm": arg / n * 1000.0,
        "val_random_baseline_mm": rnd / n * 1000.0,
        "val_nearest_point_mm": near / n * 1000.0,
    }


def _init_encoder(
    model_cfg: MPPredictorConfig, init: DeformerNet, source: str
) -> tuple[MPPredictorConfig, dict]:
    """(the config with the DeformerNet's encoder, the encoder's weights)."""
    enc = init.cfg.encoder
    if len(enc.npoints) + 1 != len(model_cfg.fp):
        raise ValueError(
            f"--init {source}: its encoder has {len(enc.npoints)} sampled layers, --model.fp "
            f"has {len(model_cfg.fp)} levels (need {len(enc.npoints) + 1})"
        )
    return dataclasses.replace(model_cfg, encoder=enc), init.encoder.state_dict()


def _with_arms(state: dict, have: int, want: int) -> dict:
    """A predictor's weights for `want` channels (`want` >= `have`): as they are, or a
    one-arm scoring layer copied into both channels of a two-arm one."""
    if have == want:
        return state
    state = dict(state)
    state["out.weight"] = state["out.weight"].repeat(want, 1)
    state["out.bias"] = state["out.bias"].repeat(want)
    return state


class PredictorTask(TrainTask):
    """The dense predictor's label for the shared loop: a soft target over the initial points,
    cross-entropy (KL reported beside it)."""

    command = "train-mp-predictor"
    title = "predictor"
    csv_fields = CSV_FIELDS
    score_key = "val_argmax_error_mm"
    fallback_key = "train_kl"
    cfg: MPPredictorTrainConfig

    @property
    def max_val_examples(self) -> int | None:
        return self.cfg.max_val_examples

    def build_model(self) -> MPPredictor:
        cfg = self.cfg
        encoder_state, full_state = None, None
        if cfg.init is not None:
            roles = (MPPredictor.role, *DEFORMERNET_ROLES)  # shipped: mp_predictor/ first
            init = PretrainedModel.from_pretrained(cfg.init, roles=roles)
            if isinstance(init, MPPredictor):
                arms = max(init.cfg.arms, cfg.model.arms)  # a two-arm one stays two-arm
                cfg.model = dataclasses.replace(init.cfg, arms=arms)
                full_state = _with_arms(init.state_dict(), init.cfg.arms, arms)
            else:
                cfg.model, encoder_state = _init_encoder(cfg.model, init, cfg.init)
        model = MPPredictor(cfg.model)
        if encoder_state is not None:
            model.encoder.load_state_dict(encoder_state)
        if full_state is not None:
            model.load_state_dict(full_state)
        return model

    def open_data(self) -> tuple[Dataset, Dataset, dict[str, Any]]:
        cfg = self.cfg
        return open_mp_datasets(
            cfg.data, cfg.schedule.val_fraction, cfg.schedule.seed, cfg.goals, cfg.model.arms
        )

    def check_data(self, train_set: Dataset) -> None:
        n_points = train_set[0]["cloud"].shape[0]
        if n_points != self.cfg.model.encoder.num_points:
            raise ValueError(
                f"--data {self.cfg.data}: clouds have {n_points} points, the encoder takes "
                f"{self.cfg.model.encoder.num_points} (--model.encoder.num-points)"
            )

    def loss(self, out: Tensor, batch: dict[str, Any], n: int) -> tuple[Tensor, dict[str, Tensor]]:
        ce, kl = predictor_loss(out, batch["cloud"], _label_points(batch), self.cfg.sigma)
        objective = ce.mean() if len(ce) == n else ce.sum() / n
        return objective, {"ce": ce.detach().sum(), "kl": kl.detach().sum()}

    def step_sums(self, sums: dict[str, Tensor], n: int) -> dict[str, float]:
        return {"train_ce": float(sums["ce"]), "train_kl": float(sums["kl"])}

    def validate(self, model: torch.nn.Module, loader: DataLoader, ctx: Any) -> dict[str, float]:
        return _validate(model, loader, self.cfg.sigma, ctx.device)  # type: ignore[arg-type]

    def info(self, summary: dict[str, Any], ctx: Any) -> dict[str, Any]:
        return {
            "target": {
                "quantity": "softmax over the initial points of -d^2 / (2 sigma^2), d: distance "
                "to the manipulation point",
                "sigma_m": self.cfg.sigma,
            },
            "inputs": {
                "units": "m",
                "num_points": self.cfg.model.encoder.num_points,
                "order": "(initial, goal)",
            },
            "outputs": "one logit per initial point; softmax over the points"
            if self.cfg.model.arms == 1
            else "two logits per initial point, one per grasp point of a two-arm pair (no order "
            "between them); softmax over the points per channel",
            "data": summary,
            "train_config": to_dict(self.cfg),
        }

    def message(self, epoch: int, train: dict[str, float], metrics: dict[str, float]) -> str:
        txt = ""
        if metrics:
            arg, rnd, near = (
                metrics[k]
                for k in ("val_argmax_error_mm", "val_random_baseline_mm", "val_nearest_point_mm")
            )
            txt = f" val grasp error {arg:.1f} mm (random {rnd:.1f}, nearest point {near:.1f})"
        return f"train ce {train['train_ce']:.4f} kl {train['train_kl']:.4f}{txt}"


def train_mp_predictor(cfg: MPPredictorTrainConfig, command: str | None = None) -> Path:
    """Train per `cfg` with the shared loop; returns the run folder (best/ and last/ inside).

    `command`: the command line recorded in the run's provenance (default: sys.argv).
    """
    return run_task(PredictorTask(cfg), command)


__all__ = [
    "PredictorTask",
    "argmax_errors",
    "predictor_loss",
    "soft_cross_entropy",
    "soft_target",
    "train_mp_predictor",
]
