"""DeformerNet speed on this machine; prints ONE JSON object.

    python benchmarks/model.py [--threads N] [--train-steps 4] [--no-wait-policy]

* forward_b1_ms: one (current, goal) pair as the policy runs it: both clouds' geometry (FPS,
  kNN, densities) computed on the fly, both encoded, head. Median over repeats.
* forward_b1_cached_goal_ms: the servo-loop step: goal encoded once beforehand; the current
  cloud's geometry + encoding + head.
* forward_b32_ms: 32 pairs, geometry precomputed (the validation / batch-inference case).
* train_samples_per_s: training steps of batch 32 with precomputed geometry, fp32, Adam,
  the trainer's CPU defaults (micro-batches of 8, glibc malloc tuning).
* train_pairs_per_goal_4: the same with batches as `--pairs-per-goal 4` makes them (each goal
  shared by 4 consecutive pairs): encoding each shared goal once per micro-batch against
  encoding it for every pair, the same batches alternated.
* *_1thread: the same with torch.set_num_threads(1) (on this 2-core machine one thread
  was as fast or faster for batch 1: each op is too small to split well).
* --compile: also torch.compile (inductor) the encoder layers; reports the one-off compile
  seconds and the compiled figures (adds a few minutes on 2 cores; the inductor cache in
  /tmp makes a second run much faster). Without a C++ compiler it reports why and skips.
* omp_wait_policy: OMP_WAIT_POLICY as this process started (torch reads it once, at import).
  wait_policy: the cached-goal step and the training rate measured in child processes (this
  script with --quick), alternately with OMP_WAIT_POLICY unset (libgomp's default: worker
  threads spin briefly between parallel regions, what `deformernet` commands get unless the
  environment says otherwise) and PASSIVE (what `make test` and data generation set), twice
  each; medians, and default_vs_passive ratios. --no-wait-policy skips it.
* machine: the CPU (model name, family and model numbers, widest vector extension) and its
  rates measured in this run (`benchmarks/_machine.py`: a 1024^3 fp32 matmul with 1 thread and
  with all, a scalar Python loop); native_bf16 from /proc/cpuinfo (bf16 autocast only pays
  with native bf16).
* --bf16: also bf16 autocast against fp32, alternated in this run: training samples/s and the
  cached-goal step (`train_vs_fp32` = bf16 rate / fp32 rate, `forward_vs_fp32` = fp32 ms / bf16
  ms), and the largest difference of the predicted displacement (`max_abs_diff_mm`).
* roofline: what the hardware allows. `train_gflop_per_sample` and
  `forward_gflop_per_cloud` are the matrix-product FLOPs (matmul, bmm, addmm, baddbmm, conv;
  backward included) that torch's `FlopCounterMode` counts in one training step of batch 32
  (per sample) and in one cached-goal step with numba's fused kernel off (per current cloud;
  the kernel does fewer). They are set against this machine's rate on a large square fp32 matmul
  (`machine.sgemm_gflops*`, the better of 1 thread and all: the practical peak, measured here):
  `train_gflops` is the rate the training steps above reach; `train_bar_gflops` (40 samples/s
  x FLOPs per sample) is the rate the training bar needs before any memory traffic, norm or
  geometry, so with `train_bar_vs_sgemm` > 1 no fp32 implementation of this architecture
  meets it on this machine.
  `forward_bar_gflops` is the same for the 10 ms cached-goal bar (its products alone, at the
  large-GEMM rate; batch-1 products of these shapes run at a fraction of it).
* onnx: the same cached-goal servo step with the encoder in ONNX Runtime (CPU EP, all graph
  optimisations; `models.onnx_runtime`), geometry and head as in eager. Eager and ONNX (1 and 2
  intra-op threads) alternate call by call at torch's 1 and current thread count, so every
  figure sees the same load; `*_vs_eager` = eager ms / ONNX ms of the same round-robin,
  thread_cpu_ms the calling thread's CPU time (with one torch and one ORT thread all the work
  runs there: the cost without the waits a loaded machine adds), max_abs_diff_mm the largest
  output difference. Skipped (with the reason) without onnxruntime; --no-onnx skips it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import torch

from _machine import machine
from _report import add_out_option, emit
from _timing import median_ms
from _training import matmul_flops, train_samples_per_s
from deformernet.models import fused
from deformernet.models.deformernet import DeformerNet
from deformernet.models.onnx_runtime import (
    OnnxDeformerNetPolicy,
    onnxruntime_unavailable_reason,
)
from deformernet.models.policy import DeformerNetPolicy
from deformernet.training.config import TrainConfig
from deformernet.training.loop import cpu_has_native_bf16, tune_malloc
from deformernet.training.precompute import GeometryCache, collate_pairs
from deformernet.training.synthetic import SyntheticPairDataset
from deformernet.training.train import train_step

WAIT_POLICY = os.environ.get("OMP_WAIT_POLICY") or "unset (libgomp default)"


def _alternated_rates(model, variants, args) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Mean training samples/s of each variant, the variants alternated twice so that all see
    the same load. `variants`: name -> (batches, TrainConfig, set-up run before its steps)."""
    rates: dict[str, list[float]] = {name: [] for name in variants}
    steps = max(1, args.train_steps // 2)
    for _ in range(2):
        for name, (batches, cfg, setup) in variants.items():
            setup()
            rates[name].append(train_samples_per_s(model, batches, cfg, args.micro_batch, steps))
    return {name: statistics.mean(r) for name, r in rates.items()}


def _median_ms(fn, repeats: int, warmup: int = 3) -> float:  # type: ignore[no-untyped-def]
    return median_ms(fn, repeats, warmup)


def _roofline(model, policy, cur, batch, cfg, micro, rate, sgemm) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """FLOPs of the training step and the cached-goal step against the machine's GEMM rate."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    per_sample = (
        matmul_flops(lambda: train_step(model, batch, opt, cfg, micro, torch.device("cpu")))
        / batch["cloud"].shape[0]
    )
    model.eval()
    available = fused.available
    fused.available = lambda: False  # count the products the kernel folds away too
    try:
        with torch.no_grad():
            per_cloud = matmul_flops(lambda: policy.predict(cur))
    finally:
        fused.available = available
        model.train()
    return {
        "train_gflop_per_sample": round(per_sample / 1e9, 3),
        "forward_gflop_per_cloud": round(per_cloud / 1e9, 3),
        "train_gflops": round(rate * per_sample / 1e9, 1),
        "train_bar_gflops": round(40 * per_sample / 1e9, 1),
        "train_bar_vs_sgemm": round(40 * per_sample / 1e9 / sgemm, 3),
        "forward_bar_gflops": round(per_cloud / 0.010 / 1e9, 1),
        "forward_bar_vs_sgemm": round(per_cloud / 0.010 / 1e9 / sgemm, 3),
    }


def _onnx_ab(model, cur, goal, repeats: int) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """Cached-goal step, eager vs ONNX Runtime, interleaved call by call (see the docstring)."""
    reason = onnxruntime_unavailable_reason()
    if reason is not None:
        return {"unavailable": reason}
    eager = DeformerNetPolicy(model)
    t0 = time.perf_counter()
    onnx = {th: OnnxDeformerNetPolicy(model, threads=th) for th in (1, 2)}
    out: dict[str, object] = {"export_and_session_s": round((time.perf_counter() - t0) / 2, 2)}
    for p in (eager, *onnx.values()):
        p.set_goal(goal)
    ref = eager.predict(cur)
    out["max_abs_diff_mm"] = float(max(abs(onnx[th].predict(cur) - ref).max() for th in onnx) * 1e3)
    out["output_mm"] = [round(float(v) * 1e3, 4) for v in ref]
    threads = torch.get_num_threads()
    for torch_threads in sorted({1, threads}):
        torch.set_num_threads(torch_threads)
        fns = {"eager": eager.predict, **{f"onnx_{th}thread": onnx[th].predict for th in onnx}}
        times: dict[str, list[float]] = {k: [] for k in fns}
        cpu: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(3):
            for fn in fns.values():
                fn(cur)
        for _ in range(repeats):
            for k, fn in fns.items():
                t, c = time.perf_counter(), time.thread_time()
                fn(cur)
                cpu[k].append(time.thread_time() - c)
                times[k].append(time.perf_counter() - t)
        med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
        tag = f"torch_{torch_threads}thread"
        out[tag] = {f"{k}_ms": round(v, 2) for k, v in med.items()}
        if torch_threads == 1:  # all work on this thread: its CPU time is the load-free cost
            cpu_ms = {k: 1e3 * statistics.median(cpu[k]) for k in ("eager", "onnx_1thread")}
            out[tag]["thread_cpu_ms"] = {k: round(v, 2) for k, v in cpu_ms.items()}
            out[tag]["thread_cpu_onnx_1thread_vs_eager"] = round(
                cpu_ms["eager"] / cpu_ms["onnx_1thread"], 3
            )
        for k in onnx:
            out[tag][f"onnx_{k}thread_vs_eager"] = round(med["eager"] / med[f"onnx_{k}thread"], 3)
    torch.set_num_threads(threads)
    return out


def _wait_policy_ab(args) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """The --quick figures in child processes, OMP_WAIT_POLICY unset and PASSIVE alternated."""
    runs: dict[str, list[dict[str, float]]] = {"default": [], "PASSIVE": []}
    cmd = [sys.executable, __file__, "--quick", "--repeats", str(args.repeats)]
    cmd += ["--train-steps", str(args.train_steps), "--micro-batch", str(args.micro_batch)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    for _ in range(2):
        for name in runs:
            env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
            if name == "PASSIVE":
                env["OMP_WAIT_POLICY"] = "PASSIVE"
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            runs[name].append(json.loads(out.stdout))
    med = {
        name: {k: round(statistics.median(r[k] for r in rs), 2) for k in rs[0]}
        for name, rs in runs.items()
    }
    d, p = med["default"], med["PASSIVE"]
    return {
        **med,
        "default_vs_passive": {
            "forward_b1_cached_goal_speedup": round(
                p["forward_b1_cached_goal_ms"] / d["forward_b1_cached_goal_ms"], 3
            ),
            "train_samples_per_s": round(d["train_samples_per_s"] / p["train_samples_per_s"], 3),
        },
    }


def _quick(args) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """The two bar figures alone (the wait-policy children): cached-goal step, training rate."""
    torch.manual_seed(0)
    model = DeformerNet().eval()
    policy = DeformerNetPolicy(model)
    data = SyntheticPairDataset(64, seed=0)
    policy.set_goal(data[0]["goal"].numpy())
    cur = data[0]["cloud"].numpy()
    step = _median_ms(lambda: policy.predict(cur), args.repeats)
    tune_malloc()
    model.train()
    cache = GeometryCache(data, model.cfg.encoder)
    batches = [collate_pairs([cache[i] for i in range(a, a + 32)]) for a in (0, 32)]
    cfg = TrainConfig(data="synthetic:64", out="unused")  # type: ignore[arg-type]
    rate = train_samples_per_s(model, batches, cfg, args.micro_batch, args.train_steps)
    return {"forward_b1_cached_goal_ms": step, "train_samples_per_s": rate}


def _bf16_ab(model, policy, batches, cfg, cur, goal, args) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """bf16 autocast against fp32, alternated: training samples/s (`--bf16` of `train`) and the
    cached-goal step; `emulated` says whether the CPU lacks native bf16 (then it is slower)."""
    model.train()
    cfg16 = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, bf16=True))
    rates = _alternated_rates(
        model, {"bf16": (batches, cfg16, lambda: None), "fp32": (batches, cfg, lambda: None)}, args
    )
    model.eval()
    policy.set_goal(goal)

    def step16() -> object:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return policy.predict(cur)

    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(3):
        step16(), policy.predict(cur)
    for _ in range(args.repeats):
        for half, fn in ((True, step16), (False, lambda: policy.predict(cur))):
            t0 = time.perf_counter()
            fn()
            times[half].append(1e3 * (time.perf_counter() - t0))
    diff = float(abs(torch.as_tensor(step16()) - torch.as_tensor(policy.predict(cur))).max())
    t16, t32 = rates["bf16"], rates["fp32"]
    m16, m32 = statistics.median(times[True]), statistics.median(times[False])
    return {
        "emulated": not cpu_has_native_bf16(),
        "train_samples_per_s": round(t16, 2),
        "train_samples_per_s_fp32": round(t32, 2),
        "train_vs_fp32": round(t16 / t32, 3),
        "forward_b1_cached_goal_ms": round(m16, 2),
        "forward_b1_cached_goal_ms_fp32": round(m32, 2),
        "forward_vs_fp32": round(m32 / m16, 3),
        "max_abs_diff_mm": round(1e3 * diff, 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--train-steps", type=int, default=4)
    parser.add_argument("--micro-batch", type=int, default=8)
    parser.add_argument("--compile", action="store_true", help="also measure torch.compile")
    parser.add_argument("--no-onnx", action="store_true", help="skip the ONNX Runtime A/B")
    parser.add_argument(
        "--bf16", action="store_true", help="also bf16 autocast against fp32 (training, step)"
    )
    parser.add_argument(
        "--no-wait-policy", action="store_true", help="skip the OMP_WAIT_POLICY A/B (children)"
    )
    parser.add_argument("--quick", action="store_true", help=argparse.SUPPRESS)
    add_out_option(parser, "model")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        print(json.dumps(_quick(args)))
        return
    torch.manual_seed(0)
    model = DeformerNet().eval()
    policy = DeformerNetPolicy(model)
    data = SyntheticPairDataset(64, seed=0)
    cur, goal = data[0]["cloud"].numpy(), data[0]["goal"].numpy()
    load_before = os.getloadavg()[0]
    host = machine()

    result: dict[str, object] = {}
    result["forward_b1_ms"] = round(_median_ms(lambda: policy(cur, goal), args.repeats), 2)
    result["forward_b1_includes_geometry"] = True
    policy.set_goal(goal)
    result["forward_b1_cached_goal_ms"] = round(
        _median_ms(lambda: policy.predict(cur), args.repeats), 2
    )
    x = data[0]["cloud"][None]
    result["geometry_b1_ms"] = round(_median_ms(lambda: model.compute_geometry(x), args.repeats), 2)
    threads = torch.get_num_threads()
    if threads > 1:
        torch.set_num_threads(1)
        policy.clear_goal()
        result["forward_b1_ms_1thread"] = round(
            _median_ms(lambda: policy(cur, goal), args.repeats), 2
        )
        policy.set_goal(goal)
        result["forward_b1_cached_goal_ms_1thread"] = round(
            _median_ms(lambda: policy.predict(cur), args.repeats), 2
        )
        torch.set_num_threads(threads)

    if not args.no_onnx:
        result["onnx"] = _onnx_ab(model, cur, goal, args.repeats)

    cache = GeometryCache(data, model.cfg.encoder)
    batch = collate_pairs([cache[i] for i in range(32)])
    with torch.no_grad():
        fwd = lambda: model(  # noqa: E731
            batch["cloud"], batch["goal"], batch["cloud_geometry"], batch["goal_geometry"]
        )
        result["forward_b32_ms"] = round(_median_ms(fwd, max(3, args.repeats // 6), 1), 1)
    result["forward_b32_includes_geometry"] = False

    # Training, as `deformernet train` runs on the CPU.
    tune_malloc()
    model.train()
    cfg = TrainConfig(data="synthetic:64", out="unused")  # type: ignore[arg-type]
    batches = [collate_pairs([cache[i] for i in range(a, a + 32)]) for a in (0, 32)]
    rate = _alternated_rates(model, {"current": (batches, cfg, lambda: None)}, args)["current"]
    # Goal-grouped batches (`--pairs-per-goal 4`): every goal shared by 4 consecutive pairs, as
    # one trajectory's checkpoints share its final shape; the same batches with each shared goal
    # encoded once per micro-batch (goal_key) and with every pair's goal encoded (no key).
    shared = [{**data[i], "goal": data[(i // 4) * 4]["goal"]} for i in range(64)]
    scache = GeometryCache(shared, model.cfg.encoder)
    grouped = [collate_pairs([scache[i] for i in range(a, a + 32)]) for a in (0, 32)]
    ungrouped = [{k: v for k, v in b.items() if k != "goal_key"} for b in grouped]
    share = _alternated_rates(
        model, {"once": (grouped, cfg, lambda: None), "every": (ungrouped, cfg, lambda: None)}, args
    )
    once, every = share["once"], share["every"]
    result["train_pairs_per_goal_4"] = {
        "train_samples_per_s": round(once, 2),
        "each_goal_encoded_per_pair": round(every, 2),
        "vs_each_goal_encoded": round(once / every, 3),
    }
    result["roofline"] = _roofline(
        model,
        policy,
        cur,
        batches[0],
        cfg,
        args.micro_batch,
        rate,
        max(host["sgemm_gflops"], host["sgemm_gflops_1thread"]),
    )
    result["train_samples_per_s"] = round(rate, 2)
    result["train_batch"] = 32
    result["train_micro_batch"] = args.micro_batch
    result["train_dtype"] = "float32"

    if args.compile:
        model.eval()
        reason = model.enable_compile()
        if reason is not None:
            result["compile"] = {"unavailable": reason}
        else:
            comp = model.encoder.compiled
            policy.set_goal(goal)  # compiles the batch-1 graph
            fwd_compile_s = comp.compile_seconds
            compiled = {
                "compile_s_inference": round(fwd_compile_s, 1),
                "forward_b1_cached_goal_ms": round(
                    _median_ms(lambda: policy.predict(cur), args.repeats), 2
                ),
            }
            model.train()
            t0 = time.perf_counter()
            rate_c = train_samples_per_s(model, batches, cfg, args.micro_batch, args.train_steps)
            compiled["compile_s_training"] = round(comp.compile_seconds - fwd_compile_s, 1)
            compiled["train_samples_per_s"] = round(rate_c, 2)
            compiled["train_wall_s_with_compile"] = round(time.perf_counter() - t0, 1)
            compiled["active"] = comp.active
            compiled["fallback"] = comp.failure
            result["compile"] = compiled
            model.enable_compile(False)

    if args.bf16:
        result["bf16"] = _bf16_ab(model, policy, batches, cfg, cur, goal, args)

    if not args.no_wait_policy:
        result["wait_policy"] = _wait_policy_ab(args)

    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    result["threads"] = torch.get_num_threads()
    result["omp_wait_policy"] = WAIT_POLICY
    result["params"] = model.num_parameters
    result["loadavg_1min_before"] = round(load_before, 2)
    result["machine"] = host
    result["native_bf16"] = cpu_has_native_bf16()
    result["torch"] = torch.__version__
    emit(result, args.out)


if __name__ == "__main__":
    main()
