"""Transporter keypoints on organized clouds: outputs, training signal, 3D lookup, I/O, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from deformernet.commands.train_keypoints import main
from deformernet.models.config import KeypointConfig
from deformernet.models.keypoints import (
    KeypointNet,
    PinholeView,
    check_organized,
    keypoint_positions,
    object_mask,
    organize_cloud,
    pool_to_size,
    sample_at,
)
from deformernet.training.keypoints import OrganizedPairs, correspondence_loss
from tests.control._helpers import box

torch.set_num_threads(1)
VIEW = PinholeView()
TINY = {"num_keypoints": 6, "image_size": 32, "widths": (8, 16), "center": (0.0, 0.0, 0.03)}


def synthetic_pairs(n: int, size: int = 32, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    src, tgt = [], []
    for _ in range(n):
        src.append(organize_cloud(box(rng), VIEW, size))
        tgt.append(organize_cloud(box(rng, lift=rng.uniform(0.02, 0.05)), VIEW, size))
    return torch.from_numpy(np.stack(src)), torch.from_numpy(np.stack(tgt))


def test_keypoints_are_finite_and_inside_the_image() -> None:
    torch.manual_seed(0)
    net = KeypointNet(KeypointConfig(**TINY, scale=0.05))
    src, tgt = synthetic_pairs(3)
    s = net.cfg.image_size
    for scale_weights in (1.0, 200.0):  # 200: saturated softmax, one-hot heatmaps
        with torch.no_grad():
            net.heatmap_head.weight.mul_(scale_weights)
            uv = net.keypoints(src)
        assert uv.shape == (3, 6, 2)
        assert torch.isfinite(uv).all()
        assert (uv >= 0).all() and (uv <= s - 1).all()
    uv, xyz = net.detect(src[0].numpy())
    pts = src[0].numpy()[object_mask(src[0].numpy())]
    assert np.isfinite(xyz).all() and xyz.shape == (6, 3)
    assert (xyz >= pts.min(0) - 1e-6).all() and (xyz <= pts.max(0) + 1e-6).all()
    out = net(src, tgt)
    assert out.reconstruction.shape == (3, 4, s, s) and torch.isfinite(out.loss)


def test_transport_loss_decreases_on_a_tiny_batch() -> None:
    torch.manual_seed(0)
    src, tgt = synthetic_pairs(4, seed=1)
    net = KeypointNet(KeypointConfig(**TINY, scale=0.05))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    head0 = net.heatmap_head.weight.detach().clone()
    losses = []
    for _ in range(30):
        out = net(src, tgt)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) < 0.5 * losses[0], losses
    # The loss reaches the keypoints: the heatmap head learned too (through the transport).
    assert (net.heatmap_head.weight - head0).abs().max() > 1e-3


def test_keypoint_positions_bilinear_and_nearest_object_pixel() -> None:
    img = np.zeros((8, 8, 3), np.float32)
    rows, cols = np.mgrid[2:6, 2:6]
    img[2:6, 2:6] = np.stack([cols * 0.01, rows * 0.02, np.full(cols.shape, 0.5)], -1)
    uv = np.array([[3.25, 4.5], [0.0, 0.0], [7.0, 3.0]])
    xyz = keypoint_positions(img, uv)
    np.testing.assert_allclose(xyz[0], [0.0325, 0.09, 0.5], atol=1e-6)  # exact: linear field
    np.testing.assert_allclose(xyz[1], img[2, 2], atol=1e-6)  # nearest object pixel
    np.testing.assert_allclose(xyz[2], img[3, 5], atol=1e-6)
    # At the object's edge only the object neighbours count (never the zeros around it).
    edge = keypoint_positions(img, np.array([[5.5, 3.0]]))[0]
    np.testing.assert_allclose(edge, img[3, 5], atol=1e-6)


def test_pooling_matches_the_dataset_and_the_camera_is_reproduced(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    from deformernet.data.trajectories import pool_organized
    from deformernet.sim.objects import sample_object
    from deformernet.sim.world import SimWorld

    world = SimWorld()
    obs = world.reset(sample_object("box", 5, True, np.random.default_rng(0), 150), 0)
    world.close()
    pooled = pool_organized(obs.organized, 64)
    np.testing.assert_array_equal(pool_to_size(obs.organized, 64), pooled)
    # Re-organizing the cloud through the recorded pinhole camera gives the same image.
    for cloud in (obs.raw_cloud, obs.cloud):
        mine = organize_cloud(cloud, VIEW, 64)
        a, b = object_mask(pooled), object_mask(mine)
        iou = (a & b).sum() / (a | b).sum()
        assert iou > 0.8, iou
        assert np.abs(pooled[a & b] - mine[a & b]).mean() < 0.003


def test_bad_inputs_fail_clearly() -> None:
    with pytest.raises(ValueError, match="NaN"):
        check_organized(np.full((4, 4, 3), np.nan))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        check_organized(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="no pixel is on the object"):
        check_organized(np.zeros((4, 4, 3)))
    net = KeypointNet(KeypointConfig(**TINY))
    with pytest.raises(ValueError, match=r"expected \[B, 32, 32, 3\]"):
        net.keypoints(torch.zeros(1, 30, 30, 3))
    bad = torch.zeros(1, 32, 32, 3)
    bad[0, 3, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        net.keypoints(bad)
    with pytest.raises(ValueError, match="cannot be pooled"):
        net.detect(np.ones((50, 50, 3)))
    with pytest.raises(ValueError, match="uv"):
        keypoint_positions(np.ones((4, 4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-empty"):
        organize_cloud(np.zeros((0, 3)), VIEW)
    with pytest.raises(ValueError, match="NaN"):
        organize_cloud(np.array([[0.0, np.nan, 0.0]]), VIEW)
    with pytest.raises(ValueError, match="inside the camera"):
        organize_cloud(np.array([[5.0, 5.0, -3.0]]), VIEW)
    with pytest.raises(ValueError, match="divisible"):
        KeypointConfig(image_size=30, widths=(8, 16, 32))
    with pytest.raises(ValueError, match="num_keypoints"):
        KeypointConfig(num_keypoints=0)


def test_checkpoint_round_trip_and_damaged_files(tmp_path: Path) -> None:
    torch.manual_seed(3)
    net = KeypointNet(KeypointConfig(**TINY, scale=0.05))
    net.save_pretrained(tmp_path / "kp", {"camera": {"fovy": 55.0}})
    loaded = KeypointNet.from_pretrained(tmp_path / "kp")
    config = loaded.info
    src, _ = synthetic_pairs(1)
    with torch.no_grad():
        torch.testing.assert_close(loaded.keypoints(src), net.eval().keypoints(src))
    assert config["format"] == "deformernet-keypoints" and config["camera"]["fovy"] == 55.0
    with pytest.raises(FileNotFoundError, match="nope"):
        KeypointNet.from_pretrained(tmp_path / "nope")
    weights = tmp_path / "kp" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(ValueError, match="safetensors"):
        KeypointNet.from_pretrained(tmp_path / "kp")
    cfg = tmp_path / "kp" / "config.json"
    cfg.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a model config"):
        KeypointNet.from_pretrained(tmp_path / "kp")


def test_material_images_name_the_rest_position_of_what_each_pixel_sees(
    tiny_box_data: Path,
) -> None:
    from deformernet.data.dataset import TrajectoryStore

    store = TrajectoryStore(tiny_box_data)
    assert store.has_material
    for t in (0, 1):
        ci, start, count = store.trajectories[t]
        org = store.read(ci, "organized", slice(start, start + count))
        mat = store.read(ci, "material", slice(start, start + count))
        assert mat.shape == org.shape
        on = np.any(org != 0, axis=-1)
        np.testing.assert_array_equal(np.any(mat != 0, axis=-1), on)
        # The first checkpoint of the first trajectory is the just-grasped, un-deformed
        # object: every pixel shows (nearly) its own rest position.
        moved = np.linalg.norm(org - mat, axis=-1)
        if t == 0:
            assert np.median(moved[0][on[0]]) < 0.002
        # At the goal the material differs from the current surface by how far it moved, and
        # the rest positions stay inside the rest object (the first view).
        goal_moved = moved[-1][on[-1]]
        tool_move = np.linalg.norm(
            store.chunks[ci].tool_position[start + count - 1]
            - store.chunks[ci].tool_position[store.chunks[ci].traj_start[0]]
        )
        assert goal_moved.max() > 0.5 * tool_move > 0.003
        rest = org[0][on[0]] if t == 0 else None
        if rest is not None:
            lo, hi = rest.min(0) - 0.01, rest.max(0) + 0.01
            assert ((mat[-1][on[-1]] >= lo) & (mat[-1][on[-1]] <= hi)).all()


def test_sample_at_and_the_correspondence_loss() -> None:
    img = torch.zeros(1, 8, 8, 3)
    img[0, 2:6, 2:6] = torch.tensor([1.0, 2.0, 3.0])
    img[0, 2:6, 5] = torch.tensor([5.0, 2.0, 3.0])  # column 5 differs
    uv = torch.tensor([[[3.0, 3.0], [5.0, 4.0], [0.0, 0.0]]], requires_grad=True)
    val = sample_at(img, uv, std_px=0.3)
    torch.testing.assert_close(val[0, 0], torch.tensor([1.0, 2.0, 3.0]), atol=0.03, rtol=0)
    torch.testing.assert_close(val[0, 1], torch.tensor([5.0, 2.0, 3.0]), atol=0.03, rtol=0)
    assert torch.isfinite(val).all()  # off the object: the nearest object pixels' value
    wide = sample_at(img, uv, std_px=1.0)
    wide[0, 0, 0].backward()
    assert uv.grad[0, 0, 0] > 0  # moving right, towards column 5, raises the value
    with pytest.raises(ValueError, match="sample_at"):
        sample_at(img[0], uv, 1.0)

    torch.manual_seed(0)
    net = KeypointNet(KeypointConfig(**TINY, scale=0.05))
    src, tgt = synthetic_pairs(2, seed=3)
    with torch.no_grad():
        out = net(src, src)
    same = {"source_material": src, "target_material": src}
    assert float(correspondence_loss(net, out, same)) < 1e-10  # same view, same keypoints
    shifted = {"source_material": src, "target_material": src + 0.01 * (src != 0)}
    expected = 3 * 0.01**2 / 0.05**2  # every keypoint 1 cm off in x, y and z, in scale units
    assert float(correspondence_loss(net, out, shifted)) == pytest.approx(expected, rel=1e-3)


def test_correspondence_loss_teaches_the_keypoints_to_track(tiny_box_data: Path) -> None:
    """On real (source, goal) views, optimising transport + correspondence lowers the distance
    between the material points under matching keypoints."""
    from deformernet.data.dataset import open_organized_datasets

    pairs, _, _ = open_organized_datasets(tiny_box_data, 0.0, 0, split_by="pair")
    data = OrganizedPairs(pairs, material=True)
    batch = {k: torch.stack([data[i][k] for i in range(0, len(data), 2)]) for k in data[0]}
    torch.manual_seed(0)
    net = KeypointNet(KeypointConfig(**TINY, scale=0.05))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        out = net(batch["source"], batch["target"])
        corr = correspondence_loss(net, out, batch)
        first = float(corr.detach()) if first is None else first
        opt.zero_grad()
        (out.loss + corr).backward()
        opt.step()
    assert float(corr.detach()) < 0.5 * first, (first, float(corr.detach()))


def test_train_keypoints_command(tiny_box_data: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "kp_run"
    args = ["--data", str(tiny_box_data), "--out", str(run), "--epochs", "2", "--batch-size", "4"]
    args += ["--model.image-size", "32", "--model.widths", "8", "16"]
    args += ["--model.num-keypoints", "5", "--val-fraction", "0.5", "--no-progress"]
    main(args)
    assert "wrote" in capsys.readouterr().out
    config = json.loads((run / "best" / "config.json").read_text())
    assert config["architecture"]["num_keypoints"] == 5
    assert config["camera"]["fovy"] == 55.0 and config["camera"]["width"] == 256
    assert 0.0 < config["architecture"]["scale"] < 1.0  # set from the data, not the default
    assert config["data"]["split_by"] == "pair"
    # The grasp error of the heuristic on held-out views is measured next to the loss.
    m = config["metrics"]
    assert m["val_mp_error_mm"] >= 0 and m["val_random_mp_error_mm"] > 0
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 3 and rows[0].startswith("epoch,lr,train_loss,val_loss")
    model = KeypointNet.from_pretrained(run)  # a run folder resolves to its best/
    assert model.cfg.image_size == 32
    with pytest.raises(FileExistsError, match="already holds"):
        main(args)
    with pytest.raises(ValueError, match="image-size"):
        main(["--data", str(tiny_box_data), "--out", str(tmp_path / "other"), "--no-progress"])

    # Fine-tune it with the material-correspondence term: architecture and normalisation come
    # from the initial run, and the held-out correspondence error is logged.
    tuned = tmp_path / "kp_tuned"
    main(
        ["--data", str(tiny_box_data), "--out", str(tuned), "--init", str(run), "--epochs", "1"]
        + ["--batch-size", "4", "--val-fraction", "0.5", "--correspondence-weight", "1"]
        + ["--no-progress"]
    )
    tuned_cfg = json.loads((tuned / "last" / "config.json").read_text())
    assert tuned_cfg["architecture"] == config["architecture"]
    assert tuned_cfg["metrics"]["val_correspondence_mm"] > 0
    assert tuned_cfg["metrics"]["train_correspondence"] > 0
    assert "val_correspondence_mm" in (tuned / "metrics.csv").read_text().splitlines()[0]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(
            [
                "--data",
                str(tiny_box_data),
                "--out",
                str(tmp_path / "x"),
                "--correspondence-weight",
                "-1",
            ]
        )
    assert "correspondence_weight" in " ".join(capsys.readouterr().err.split())
