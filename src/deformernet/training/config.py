"""`TrainConfig`: the single source of truth for `deformernet train` (CLI flags come from it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from deformernet.models.deformernet import DeformerNetConfig


@dataclass
class TrainConfig:
    """Train DeformerNet on (current cloud, goal cloud) -> tool displacement pairs.

    Defaults follow the original: MSE on displacements in millimetres, Adam, lr 1e-3 decayed
    x0.1 every 50 epochs, batch 32, xavier-normal init. The original trained 240-360 epochs.
    """

    data: str
    """dataset folder (see deformernet.data), or `synthetic:N` for N generated smoke-test pairs"""
    out: Path
    """run folder: checkpoints (best/, last/), metrics.csv, tensorboard/, resolved_config.json"""
    epochs: int = 150
    batch_size: int = 32
    """samples per optimizer step, summed over all processes of a torchrun job"""
    lr: float = 1e-3
    lr_step_epochs: int = 50
    """multiply the learning rate by `lr_gamma` every this many epochs"""
    lr_gamma: float = 0.1
    weight_decay: float = 0.0
    val_fraction: float = 0.1
    """share of the pairs held out for validation (split with `seed`)"""
    seed: int = 0
    label_scale: float = 1000.0
    """labels (metres) are multiplied by this for the loss: 1000 trains in millimetres"""
    model: DeformerNetConfig = field(default_factory=DeformerNetConfig)
    device: str = "cpu"
    """`cpu`, `cuda` or `cuda:N`; under torchrun `cuda` means each process's local GPU"""
    bf16: bool = False
    """bfloat16 autocast for the forward pass (CPU or GPU); on a CPU without native bf16
    (AVX512-BF16/AMX, see `lscpu`) it is emulated, slower than fp32, and the run warns so"""
    compile: bool = False
    """torch.compile (inductor) the encoder layers: faster steps after a one-off compile of
    about a minute per input shape on 2 cores; without a C++ compiler it warns and runs eagerly"""
    micro_batch: int | None = None
    """pairs per forward/backward chunk (gradients are accumulated, so the update is the same);
    default: 8 on the CPU (measured fastest of 2/4/8/16/32 there, and it bounds activation
    memory); the whole per-process batch on a GPU"""
    threads: int | None = None
    """torch CPU threads per process; default: the cores divided among the local processes"""
    num_workers: int = 0
    """DataLoader worker processes (geometry is precomputed, so 0 is usually fastest)"""
    precompute_geometry: bool = True
    """compute every cloud's FPS/kNN/density once before training (else: lazily, cached)"""
    init: str | None = None
    """start from this checkpoint's weights (fine-tuning: a new optimizer and schedule); a run
    folder, its best/ or last/, or `shipped:box_5kpa`; the architecture comes from it"""
    resume: bool = False
    """continue the run in `out` from its last checkpoint (model, optimizer, scheduler, epoch)"""
    tensorboard: bool = True
    progress: bool = True
    """tqdm progress bars (rank 0 only)"""
    tune_malloc: bool = True
    """keep freed activation buffers in glibc's heap (mallopt) instead of unmapping them:
    each step would otherwise page-fault its large buffers in again"""
    max_steps_per_epoch: int | None = None
    """cap on optimizer steps per epoch (quick experiments); None = the whole training set"""

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"epochs: must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {self.batch_size}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction: must be in [0, 1), got {self.val_fraction}")
        if self.lr <= 0 or self.lr_step_epochs < 1 or self.lr_gamma <= 0:
            raise ValueError("lr and lr_gamma must be positive and lr_step_epochs >= 1")
        if self.micro_batch is not None and self.micro_batch < 1:
            raise ValueError(f"micro_batch: must be >= 1, got {self.micro_batch}")
        if self.init is not None and self.resume:
            raise ValueError("init and resume exclude each other: resume continues its own run")
        if self.label_scale <= 0:
            raise ValueError(f"label_scale: must be positive, got {self.label_scale}")


__all__ = ["TrainConfig"]
