# SAC on Ant-v5: where this departs from the SAC paper's settings (lr 3e-4, α learned), and why.
# At 300k frames, seeds 0, 1, 2 (docs/results/ant-300k-clamp-2026-12-25.md):
#   these settings                                           2,535 ± 351 (Tianshou's curve: 3,599)
#   without the clamp on log σ                               1,433 ± 263
#   Hopper-v5's preset with the contact forces observed      1,431 (seed 0)
#   the paper's settings, 1 worker × 16 envs, 2 seeds        1,811 ± 301
#   these settings, every contact margin halved              2,093 ± 206
#     (docs/results/ant-v5-margins-halved-300k-2026-12-25.md)
# Ant-v5 observes 78 contact-force values that Ant-v3 under MuJoCo 2, which the references ran,
# read as zeros; SAC's log σ is clamped to [-20, 2] as the SAC paper's code and Tianshou clamp it.
source: docs/results/ant-300k-clamp-2026-12-25.md
settings:
  env_kwargs.include_cfrc_ext_in_observation: false
  algo.log_sigma_bounds: [-20, 2]
  algo.lr: 1e-3
  algo.fixed_alpha: true
  algo.alpha_init: 0.2
  collector.envs_per_worker: 1
  collector.sync: true
  collector.frames_per_batch: 16
  publish_every: 8
