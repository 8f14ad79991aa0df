# SAC on Hopper-v5: where this departs from the SAC paper's settings (lr 3e-4, α learned), and why.
# At 100k frames, seeds 0, 1, 2 (docs/results/hopper-100k-diagnosis-2026-12-23.md):
#   the defaults (the paper's settings, the default collection shape) 767 ± 171
#   Tianshou's lr 1e-3 and α = 0.2, the default collection shape   961 ± 386
#   Tianshou's lr and α, the smallest lag (these settings)         2,180 ± 796 (Tianshou's curve: 1,766)
#   the paper's lr 3e-4 and learned α, the smallest lag            1,899 ± 1,035
# A policy acting on weights 2-3 versions old (about 250 updates) stalls on the 300-600 plateau;
# with the lag at 0 the settings matter less than three seeds can tell.
source: docs/results/hopper-100k-diagnosis-2026-12-23.md
settings:
  algo.lr: 1e-3
  algo.fixed_alpha: true
  algo.alpha_init: 0.2
  collector.envs_per_worker: 1
  collector.sync: true
  collector.frames_per_batch: 16
  publish_every: 8
