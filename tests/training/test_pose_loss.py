"""`pose_loss`: translation MSE plus the weighted geodesic angle of each arm's rotation."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from scipy.spatial.transform import Rotation

from deformernet.models.config import DeformerNetConfig
from deformernet.models.deformernet import ArmMotion
from deformernet.training.config import ROTATION_WEIGHT, TrainConfig
from deformernet.training.train import DisplacementTask, pose_loss


def about(axis: int, degrees: float, batch: int = 1) -> torch.Tensor:
    """[batch, 3, 3] rotations by `degrees` about coordinate axis `axis`."""
    vec = [0.0, 0.0, 0.0]
    vec[axis] = math.radians(degrees)
    mat = torch.tensor(Rotation.from_rotvec(vec).as_matrix(), dtype=torch.float32)
    return mat.expand(batch, 3, 3).clone()


def test_the_objective_adds_the_mse_and_each_arms_weighted_angle() -> None:
    """Two arms: a 3 mm error on one of each arm's coordinates (MSE 9 / 3 = 3 mm^2);
    rotations off by 10 and 20 degrees in every example: weight x (10 + 20) degrees in rad."""
    batch = 4
    target_t = torch.randn(batch, 2, 3)
    pred_t = target_t.clone()
    pred_t[:, :, 0] += 3.0
    target_r = torch.stack([about(0, 0, batch), about(2, 40, batch)], dim=1)
    pred_r = torch.stack([about(1, 10, batch), about(2, 20, batch)], dim=1)
    objective, sums = pose_loss(ArmMotion(pred_t, pred_r), target_t, target_r)
    want = 3.0 + ROTATION_WEIGHT * math.radians(30)
    assert objective.item() == pytest.approx(want, rel=1e-5)
    assert sums["sse"].item() == pytest.approx(9.0 * batch * 2, rel=1e-5)
    assert sums["angle_sum"].item() == pytest.approx(batch * math.radians(30), rel=1e-4)
    unweighted, _ = pose_loss(ArmMotion(pred_t, pred_r), target_t, target_r, rotation_weight=0)
    assert unweighted.item() == pytest.approx(3.0, rel=1e-5)


def test_chunks_add_up_to_the_batch_objective() -> None:
    """As a `TrainTask.loss`: each chunk's objective is its share of the batch mean."""
    g = torch.Generator().manual_seed(0)
    t, target_t = torch.randn(6, 1, 3, generator=g), torch.randn(6, 1, 3, generator=g)
    r = torch.tensor(Rotation.random(6, random_state=1).as_matrix(), dtype=torch.float32)[:, None]
    target_r = torch.tensor(Rotation.random(6, random_state=2).as_matrix(), dtype=torch.float32)
    whole, _ = pose_loss(ArmMotion(t, r), target_t, target_r[:, None])
    parts = [
        pose_loss(ArmMotion(t[s], r[s]), target_t[s], target_r[s, None], n=6)[0]
        for s in (slice(0, 2), slice(2, 6))
    ]
    torch.testing.assert_close(parts[0] + parts[1], whole)


def test_translation_only_is_the_displacement_loss_and_the_gradient_is_finite() -> None:
    """One arm without rotation: exactly `deformernet train`'s MSE; at a perfect rotation the
    geodesic term's gradient is finite (the clamped cosine)."""
    task = DisplacementTask(TrainConfig(data="synthetic:4", out=Path("unused")))
    out = torch.randn(5, 3)
    batch = {"dx": torch.randn(5, 3)}
    want, want_sums = task.loss(out, batch, 5)
    got, sums = pose_loss(ArmMotion(out[:, None], None), (batch["dx"] * 1000.0)[:, None])
    assert torch.equal(got, want) and torch.equal(sums["sse"], want_sums["sse"])

    rot = about(1, 25, 3)[:, None].requires_grad_(True)
    loss, _ = pose_loss(ArmMotion(torch.zeros(3, 1, 3), rot), torch.zeros(3, 1, 3), rot.detach())
    loss.backward()
    assert rot.grad is not None and torch.isfinite(rot.grad).all()


def test_mismatched_labels_fail_with_one_line() -> None:
    t = torch.zeros(2, 1, 3)
    with pytest.raises(ValueError, match=r"translations \(2, 1, 3\) against labels \(2, 2, 3\)"):
        pose_loss(ArmMotion(t, None), torch.zeros(2, 2, 3))
    with pytest.raises(ValueError, match="rotation labels exactly when the head has rotation"):
        pose_loss(ArmMotion(t, None), t, about(0, 5, 2)[:, None])
    with pytest.raises(ValueError, match="rotation labels exactly when the head has rotation"):
        pose_loss(ArmMotion(t, about(0, 5, 2)[:, None]), t)


def test_deformernet_train_refuses_a_pose_head() -> None:
    """A two-arm rotation head: no dataset holds two arms' rotations."""
    cfg = TrainConfig(
        data="synthetic:4", out=Path("unused"), model=DeformerNetConfig(arms=2, rotation=True)
    )
    with pytest.raises(ValueError, match="--model.arms 2 --model.rotation True"):
        DisplacementTask(cfg).check_data([])  # type: ignore[arg-type]
