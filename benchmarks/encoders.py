"""Speed of cheaper encoder architectures against the default; prints ONE JSON object.

    python benchmarks/encoders.py [--train-steps 4] [--blocks 5]

Speed only: none of the variants is trained, so nothing here says how well one would servo.
The variants narrow the two knobs that set the encoder's matrix-product FLOPs
(docs/performance.md): the WeightNet's output width (`weightnet_out`, the 16 kernel weights
per neighbour) and the sampled layers' widths (`mlps`). For each: parameters, matrix-product
GFLOP per training sample (torch's FlopCounterMode, forward and backward of batch 32),
training samples/s (batch 32, fp32, precomputed geometry, the trainer's CPU defaults), and the
cached-goal batch-1 step (geometry + encoder + head). The variants alternate (training twice,
the step in blocks of 10 calls) so that all see the same load; `*_vs_default` are ratios to
the default of the same run. `machine`: the CPU and its rates (`benchmarks/_machine.py`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import statistics

import torch

from _machine import machine
from _report import add_out_option, emit
from _timing import alternated_block_medians
from _training import matmul_flops, train_samples_per_s
from deformernet.models.config import DeformerNetConfig, EncoderConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.models.policy import DeformerNetPolicy
from deformernet.training.config import TrainConfig
from deformernet.training.loop import tune_malloc
from deformernet.training.precompute import GeometryCache, collate_pairs
from deformernet.training.synthetic import SyntheticPairDataset
from deformernet.training.train import train_step

BASE = EncoderConfig()
VARIANTS = {
    "default": BASE,
    "weightnet_out_8": dataclasses.replace(BASE, weightnet_out=8),
    "half_width": dataclasses.replace(BASE, mlps=((32,), (64,), (256,))),
    "half_width_weightnet_out_8": dataclasses.replace(
        BASE, mlps=((32,), (64,), (256,)), weightnet_out=8
    ),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-steps", type=int, default=4, help="timed steps per alternation")
    ap.add_argument("--blocks", type=int, default=5, help="10-call blocks of the batch-1 step")
    add_out_option(ap, "encoders")
    args = ap.parse_args()
    if args.train_steps < 1 or args.blocks < 1:
        ap.error("--train-steps and --blocks must be at least 1")
    host = machine()
    tune_malloc()
    data = SyntheticPairDataset(64, seed=0)
    cur, goal = data[0]["cloud"].numpy(), data[0]["goal"].numpy()
    cfg = TrainConfig(data="synthetic:64", out="unused")  # type: ignore[arg-type]
    cpu = torch.device("cpu")
    runs = {}
    for name, enc in VARIANTS.items():
        torch.manual_seed(0)
        model = DeformerNet(DeformerNetConfig(encoder=enc))
        cache = GeometryCache(data, enc)
        batches = [collate_pairs([cache[i] for i in range(a, a + 32)]) for a in (0, 32)]
        runs[name] = (model, batches, DeformerNetPolicy(model))

    out: dict[str, dict[str, float]] = {}
    for name, (model, batches, _) in runs.items():
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        step = functools.partial(train_step, model, batches[0], opt, cfg, 8, cpu)
        flops = matmul_flops(step)
        out[name] = {
            "params": model.num_parameters,
            "train_gflop_per_sample": round(flops / 32 / 1e9, 3),
        }

    rates: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(2):
        for name, (model, batches, _) in runs.items():
            rates[name].append(train_samples_per_s(model, batches, cfg, 8, args.train_steps))

    for model, _, policy in runs.values():
        model.eval()
        policy.set_goal(goal)
    step_ms = alternated_block_medians(
        {name: functools.partial(policy.predict, cur) for name, (_, _, policy) in runs.items()},
        args.blocks,
    )

    for name in runs:
        out[name]["train_samples_per_s"] = round(statistics.mean(rates[name]), 2)
        out[name]["forward_b1_cached_goal_ms"] = round(step_ms[name], 2)
    base = out["default"]
    for row in out.values():
        row["train_vs_default"] = round(row["train_samples_per_s"] / base["train_samples_per_s"], 3)
        row["step_vs_default"] = round(
            base["forward_b1_cached_goal_ms"] / row["forward_b1_cached_goal_ms"], 3
        )
    emit(
        {
            "variants": out,
            "configs": {name: dataclasses.asdict(enc) for name, enc in VARIANTS.items()},
            "trained": False,
            "threads": torch.get_num_threads(),
            "machine": host,
        },
        args.out,
    )


if __name__ == "__main__":
    main()
