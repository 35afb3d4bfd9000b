"""Baselines of the paper's comparison (docs/design.md 6), on one box and one manipulation point.

* `rrt`: RRT in the PSM's joint space with the simulator as the forward model;
* `rl`: PPO with hindsight goal relabelling, actor and critic from the DeformerNet encoder;
* `fpfh`: Hu et al. 2019, a global FPFH descriptor, PCA to 30 and an MLP on (goal - current);
* `task`: the shared setting (object, grasp, goals) and its PPO environment.

`deformernet evaluate baselines` (`deformernet.evaluation.baselines`) runs all of them and
DeformerNet on the same goals.

Submodules are imported on use, so importing this package stays cheap.
"""
