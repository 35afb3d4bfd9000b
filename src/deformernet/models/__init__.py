"""Learned models: the PointConv encoder, DeformerNet, and the inference policy."""
