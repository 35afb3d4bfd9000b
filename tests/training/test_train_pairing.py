"""`deformernet train --pairing later`: the trainer opens every later pair of each trajectory."""

from __future__ import annotations

from deformernet.data.dataset import TrajectoryStore
from deformernet.training.config import TrainConfig
from deformernet.training.train import DisplacementTask


def test_train_pairing_later_trains_on_the_later_pairs(tiny_box_data, tmp_path):
    cfg = TrainConfig(data=str(tiny_box_data), out=tmp_path / "run", pairing="later")
    train, val, summary = DisplacementTask(cfg).open_data()
    assert summary["pairing"] == "later"
    later, _ = TrajectoryStore(tiny_box_data).pair_table(pairing="later")
    final, _ = TrajectoryStore(tiny_box_data).pair_table()
    assert len(train) + len(val) == len(later) > len(final)
