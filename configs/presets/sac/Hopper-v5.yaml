# SAC on Hopper-v5: where this departs from the SAC paper's settings (lr 3e-4, α learned), and why.
# At 100k frames, 3 seeds each (docs/results/hopper-100k-diagnosis-2026-12-23.md):
#   the paper's settings, the default collection shape          ~390-1,400
#   Tianshou's lr 1e-3 and α = 0.2, the default shape            961 ± 386
#   Tianshou's lr and α, the smallest lag (these settings)       2,180 ± 796 (Tianshou's curve: 1,766)
# The entropy term charges about -0.3 a step against Hopper's healthy reward of 1 with a learned α;
# a policy acting on weights 2-3 versions old (about 250 updates) stalls on the 300-600 plateau.
source: docs/results/hopper-100k-diagnosis-2026-12-23.md
settings:
  algo.lr: 1e-3
  algo.fixed_alpha: true
  algo.alpha_init: 0.2
  collector.envs_per_worker: 1
  collector.sync: true
  collector.frames_per_batch: 16
  publish_every: 8
