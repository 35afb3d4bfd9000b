"""Baselines of the paper's comparison (docs/design.md 6), on one box and one manipulation point.

* `rrt`: RRT in the PSM's joint space with the simulator as the forward model;
* `rl`: PPO with hindsight goal relabelling, actor and critic from the DeformerNet encoder;
* `fpfh`: Hu et al. 2019, a global FPFH descriptor, PCA to 30 and an MLP on (goal - current);
* `evaluate`: `deformernet evaluate baselines`, all of them and DeformerNet on the same goals.

Submodules are imported on use, so importing this package stays cheap.
"""
