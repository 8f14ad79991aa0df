# SAC on Walker2d-v5: where this departs from the SAC paper's settings (lr 3e-4, α learned), and why.
# At 300k frames, seeds 0, 1, 2 (docs/results/walker2d-300k-preset-2026-12-24.md):
#   these settings (Hopper-v5's preset)            3,799 ± 395 (Tianshou's curve: 3,583)
#   the paper's settings, 1 worker × 16 envs, 2 seeds 2,422 ± 1,715
# Walker2d ends its episodes when the walker falls, as Hopper does: a policy acting on old weights
# fills the buffer with its falls, so the smallest lag is kept with Tianshou's lr and α.
source: docs/results/walker2d-300k-preset-2026-12-24.md
settings:
  algo.lr: 1e-3
  algo.fixed_alpha: true
  algo.alpha_init: 0.2
  collector.envs_per_worker: 1
  collector.sync: true
  collector.frames_per_batch: 16
  publish_every: 8
