# SAC on HalfCheetah-v5: where this departs from the SAC paper's settings (lr 3e-4, α learned), and why.
# At 100k frames, seeds 0, 1, 2, the default collection shape (docs/results/halfcheetah-100k-tianshou-settings-2026-12-24.md):
#   the paper's settings                           5,325 ± 712
#   the paper's settings at the smallest lag       5,198 ± 119
#   Tianshou's lr 1e-3 and α = 0.2 (these settings) 6,361 ± 135 (Tianshou's curve: 6,213)
# HalfCheetah's episodes never end early: the policy lag costs it nothing, so the shape stays.
source: docs/results/halfcheetah-100k-tianshou-settings-2026-12-24.md
settings:
  algo.lr: 1e-3
  algo.fixed_alpha: true
  algo.alpha_init: 0.2
