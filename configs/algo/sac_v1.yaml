# The defaults of every field, the papers' hyperparameters, are in pipeline/config.py (AlgoConfig) and
# `offpolicy train --help`; this file sets only what this algorithm differs in.
# SAC v1 (Haarnoja et al. 2018): a value network V_ψ with its target, fixed temperature.
# α = 0.2 is the paper's reward scale 5 on most MuJoCo tasks (α = 1 / reward scale).
name: sac_v1
alpha_init: 0.2
fixed_alpha: true
