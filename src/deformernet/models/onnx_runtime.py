"""Batch-1 DeformerNet encoder through ONNX Runtime (CPU), behind `runtime="onnx"`.

    from deformernet.models.onnx_runtime import OnnxDeformerNetPolicy
    policy = OnnxDeformerNetPolicy(model)   # or onnx_policy(policy) on a loaded DeformerNetPolicy
    policy.set_goal(goal); dx = policy.predict(current)

Only the encoder layers run in ONNX Runtime. The coordinate-only geometry (FPS centres, kNN
neighbours, KDE densities: numpy / open3d code that does not export) is computed exactly as the
eager policy computes it and fed to the graph as inputs; the MLP head on (goal - current) is a
few microseconds and stays in torch. The graph is exported from `_ExportEncoder`, the same
maths as `PointConvEncoder.encode_features` under no_grad, with the same parameters, rewritten
channels-last with every GroupNorm(1, C) as one LayerNorm over the flattened sample (see
`_norm`) and every Linear as a 2-D Gemm: exported as it is, `F.group_norm` on the permuted
layouts became Transpose + InstanceNormalization chains, no faster than eager torch.
Exported with the TorchScript exporter (dynamo=False, ~4 s on 2 loaded cores); dynamo=True
gave the same outputs and speed but took ~18 s.

Measured (2-core EPYC, load ~2, eager and ONNX alternated call by call, benchmarks/model.py
`onnx`): the cached-goal servo step 1.06-1.13x faster than eager (CPU time 1.07x), outputs
within 3e-6 mm. Not a large win: geometry (~half the step) is the same code, and the encoder's
float32 work is about as fast in oneDNN / torch as in MLAS. Opt-in only.

Without onnxruntime (an optional extra: `pip install deformernet[onnx]`) `onnx_policy` prints
one line and returns the eager policy unchanged.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from deformernet.models.deformernet import DeformerNet
from deformernet.models.pointconv import (
    _NARROW,
    CloudGeometry,
    PointConvSetAbstraction,
    _PointMLP,
)
from deformernet.models.policy import DeformerNetPolicy


def onnxruntime_unavailable_reason() -> str | None:
    """Why the ONNX runtime cannot be used here (None if it can)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError as exc:
        return f"onnxruntime is not installed ({exc}); pip install 'deformernet[onnx]'"
    return None


def _norm(x: Tensor, norm: nn.GroupNorm) -> Tensor:
    """GroupNorm(1, C) of a channels-last tensor [1, ..., C]: one LayerNorm over the whole
    sample whose elementwise scale and shift are the per-channel ones tiled over the points
    (ONNX Runtime folds the Tile into constants when the session starts). Measured ~1.45x less
    CPU time for the whole encoder than LayerNorm followed by a broadcast Mul and Add."""
    flat = x.reshape(x.shape[0], -1)
    reps = flat.shape[1] // norm.weight.shape[0]
    y = F.layer_norm(
        flat,
        flat.shape[1:],
        weight=norm.weight.repeat(reps),
        bias=norm.bias.repeat(reps),
        eps=norm.eps,
    )
    return y.reshape(x.shape)


def _linear(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """`F.linear` on the flattened rows: exports as one Gemm with the bias fused (a 3-D input
    exports as MatMul + a separate Add pass)."""
    y = F.linear(x.reshape(-1, x.shape[-1]), weight, bias)
    return y.reshape(*x.shape[:-1], weight.shape[0])


def _mlp_cl(net: _PointMLP, x: Tensor) -> Tensor:
    """A WeightNet / DensityNet on channels-last input [1, M, C_in] -> [1, M, C_out]."""
    last = len(net.linears) - 1
    for i, (lin, norm) in enumerate(zip(net.linears, net.norms, strict=True)):
        x = _norm(_linear(x, lin.weight, lin.bias), norm)
        x = torch.sigmoid(x) if i == last and net.last_act == "sigmoid" else torch.relu(x)
    return x


def _layer(
    layer: PointConvSetAbstraction,
    xyz: Tensor,
    features: Tensor | None,
    density: Tensor,
    centers: Tensor | None,
    neighbors: Tensor | None,
) -> tuple[Tensor, Tensor]:
    """`PointConvSetAbstraction.forward` (no_grad path) for one cloud, channels-last.

    xyz [1, N, 3], features [1, N, C] or None, density [1, N], centers [1, S], neighbors
    [1, S, K] -> (new_xyz [1, S, 3], new_features [1, S, C'])."""
    inv = (1.0 / density).unsqueeze(-1)[0]  # [N, 1]
    pts = xyz[0]
    first = layer.mlp[0]
    if layer.group_all:
        new_xyz = xyz.mean(dim=1, keepdim=True)  # [1, 1, 3]
        offsets = (pts - new_xyz[0]).unsqueeze(0)  # [1, N, 3]
        grouped_inv = inv.unsqueeze(0)  # [1, N, 1]
        grouped_feat = None if features is None else features[0].unsqueeze(0)
        feat_src = grouped_feat
        nb = None
    else:
        assert centers is not None and neighbors is not None
        nb = neighbors[0]  # [S, K]
        new_xyz = pts[centers[0]].unsqueeze(0)  # [1, S, 3]
        grouped_xyz = pts[nb]  # [S, K, 3]
        offsets = grouped_xyz - new_xyz[0].unsqueeze(1)  # [S, K, 3]
        grouped_inv = inv[nb]  # [S, K, 1]
        feat_src = None if features is None else (grouped_xyz if features is xyz else None)
    if features is None:
        h = _linear(offsets, first.weight, first.bias)
    elif layer.in_features <= _NARROW:
        if feat_src is None:
            feat_src = features[0][nb] if nb is not None else features[0].unsqueeze(0)
        h = _linear(torch.cat([offsets, feat_src], -1), first.weight, first.bias)
    else:
        w_xyz, w_feat = first.weight[:, :3], first.weight[:, 3:]
        lifted = _linear(features[0], w_feat, first.bias)  # [N, C]: on the N points once
        grouped = lifted[nb] if nb is not None else lifted.unsqueeze(0)
        h = grouped + _linear(offsets, w_xyz)
    h = torch.relu(_norm(h.unsqueeze(0), layer.mlp_norms[0]))[0]  # [S, K, C]
    for lin, norm in zip(layer.mlp[1:], layer.mlp_norms[1:], strict=True):
        h = torch.relu(_norm(_linear(h, lin.weight, lin.bias).unsqueeze(0), norm))[0]
    s, k = offsets.shape[0], offsets.shape[1]
    scale = grouped_inv / grouped_inv.amax(dim=1, keepdim=True)  # [S, K, 1]
    d_weight = _mlp_cl(layer.densitynet, scale.reshape(1, s * k, 1))  # [1, S*K, 1]
    weights = _mlp_cl(layer.weightnet, offsets.reshape(1, s * k, 3)) * d_weight  # [1, S*K, 16]
    weights = weights.reshape(s, k, -1).transpose(1, 2)  # [S, 16, K]
    conv = torch.matmul(weights, h).reshape(1, s, -1)  # [1, S, 16 * C], weight-major
    out = _linear(conv, layer.linear.weight, layer.linear.bias)
    return new_xyz, torch.relu(_norm(out, layer.norm_linear))


class _ExportEncoder(nn.Module):
    """`PointConvEncoder.encode_features` for one cloud with its geometry as flat inputs."""

    def __init__(self, model: DeformerNet) -> None:
        super().__init__()
        self.encoder = model.encoder

    def forward(self, xyz: Tensor, *geometry: Tensor) -> Tensor:
        enc = self.encoder
        n_sampled = len(enc.cfg.npoints)
        centers = geometry[:n_sampled]
        neighbors = geometry[n_sampled : 2 * n_sampled]
        densities = geometry[2 * n_sampled :]
        features = xyz if enc.cfg.xyz_as_features else None
        for i, layer in enumerate(enc.layers):
            if i < n_sampled:
                xyz, features = _layer(layer, xyz, features, densities[i], centers[i], neighbors[i])
            else:
                xyz, features = _layer(layer, xyz, features, densities[i], None, None)
        assert features is not None
        return features.reshape(1, -1)


def geometry_inputs(geometry: CloudGeometry) -> list[Tensor]:
    """A batch-1 geometry as the graph's inputs: centres, neighbours (int64), densities."""
    return [
        *(c.long() for c in geometry.centers),
        *(n.long() for n in geometry.neighbors),
        *(d.float() for d in geometry.densities),
    ]


def input_names(model: DeformerNet) -> list[str]:
    n = len(model.cfg.encoder.npoints)
    return (
        ["xyz"]
        + [f"centers{i}" for i in range(n)]
        + [f"neighbors{i}" for i in range(n)]
        + [f"density{i}" for i in range(n + 1)]
    )


@torch.no_grad()
def export_encoder(model: DeformerNet, path: str | os.PathLike[str]) -> None:
    """Export the batch-1 encoder (xyz [1, N, 3] + geometry -> feature [1, C]) to `path`."""
    model = model.eval()
    cfg = model.cfg.encoder
    gen = torch.Generator().manual_seed(0)
    xyz = torch.rand(1, cfg.num_points, 3, generator=gen) * 0.1
    geom = model.compute_geometry(xyz)
    with warnings.catch_warnings():  # tracer / deprecation chatter of the exporter
        warnings.simplefilter("ignore")
        _export(model, xyz, geom, path)


def _export(model: DeformerNet, xyz: Tensor, geom: CloudGeometry, path: object) -> None:
    torch.onnx.export(
        _ExportEncoder(model).eval(),
        (xyz, *geometry_inputs(geom)),
        str(path),
        input_names=input_names(model),
        output_names=["feature"],
        dynamo=False,
        opset_version=18,
    )


def make_session(path: str | os.PathLike[str], threads: int = 1):  # type: ignore[no-untyped-def]
    """An ONNX Runtime CPU session, all graph optimisations, `threads` intra-op threads."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # No busy-waiting of the pool's threads between runs: on 2 shared cores a spinning ORT
    # thread took the core that the next eager step (or the physics) needed.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


class OnnxEncoder:
    """The exported encoder of `model` in an ONNX Runtime session: (xyz, geometry) -> [1, C]."""

    def __init__(self, model: DeformerNet, threads: int = 1) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "encoder.onnx")
            export_encoder(model, path)
            self.session = make_session(path, threads)
        self.names: Sequence[str] = input_names(model)

    def __call__(self, xyz: Tensor, geometry: CloudGeometry) -> Tensor:
        arrays = [xyz.detach().cpu().float(), *geometry_inputs(geometry)]
        pairs = zip(self.names, arrays, strict=True)
        feeds = {n: np.ascontiguousarray(a.cpu().numpy()) for n, a in pairs}
        return torch.from_numpy(self.session.run(None, feeds)[0])


class OnnxDeformerNetPolicy(DeformerNetPolicy):
    """`DeformerNetPolicy` whose encoder runs in ONNX Runtime (CPU only, batch 1).

    Same inputs, geometry, head and outputs as the eager policy (float32 rounding aside:
    outputs agree to ~1e-4 relative, the level at which eager float32 itself depends on batch
    composition).
    """

    runtime = "onnx"

    def __init__(self, model: DeformerNet, *args: object, threads: int = 1, **kwargs: object):
        super().__init__(model, *args, **kwargs)  # type: ignore[arg-type]
        if self.device.type != "cpu":
            raise ValueError("OnnxDeformerNetPolicy: CPU only (use the eager policy on GPUs)")
        self.onnx_encoder = OnnxEncoder(self.model, threads=threads)

    @torch.no_grad()
    def encode(self, cloud: object, name: str = "cloud") -> torch.Tensor:
        xyz = self._prepare(cloud, name)
        return self.onnx_encoder(xyz, self.model.compute_geometry(xyz))


def onnx_policy(policy: DeformerNetPolicy, threads: int = 1) -> DeformerNetPolicy:
    """The same policy with its encoder in ONNX Runtime; the eager one (with a one-line
    message) when onnxruntime is missing or the policy is not on the CPU."""
    reason = onnxruntime_unavailable_reason()
    if reason is None and policy.device.type != "cpu":
        reason = f"the policy runs on {policy.device}, ONNX Runtime is used on the CPU only"
    if reason is not None:
        print(f"deformernet: --policy.runtime onnx unavailable, running eagerly: {reason}")
        return policy
    out = OnnxDeformerNetPolicy(
        policy.model, label_scale=policy.label_scale, min_points=policy.min_points, threads=threads
    )
    out._goal_feat = policy._goal_feat
    return out


__all__ = [
    "OnnxDeformerNetPolicy",
    "OnnxEncoder",
    "export_encoder",
    "onnx_policy",
    "onnxruntime_unavailable_reason",
]
