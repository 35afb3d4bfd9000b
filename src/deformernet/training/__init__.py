"""Training DeformerNet: config, geometry precomputation, trainer (single process and DDP)."""
