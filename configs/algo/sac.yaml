# The defaults of every field, the papers' hyperparameters, are in pipeline/config.py (AlgoConfig) and
# `offpolicy train --help`; this file sets only what this algorithm differs in.
# SAC v2 (Haarnoja et al. 2019): twin critics, learned temperature. The recommended hyperparameters (Haarnoja et al. 2019, table 1).
