# The defaults of every field, the papers' hyperparameters, are in pipeline/config.py (AlgoConfig) and
# `offpolicy train --help`; this file sets only what this algorithm differs in.
# TD3 (Fujimoto et al. 2018): twin critics, delayed policy updates, target policy smoothing.
name: td3
