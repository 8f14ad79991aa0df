# The defaults of every field, the papers' hyperparameters, are in pipeline/config.py (AlgoConfig) and
# `offpolicy train --help`; this file sets only what this algorithm differs in.
# DDPG (Lillicrap et al. 2015): one critic, target actor and critic, an actor step every update.
name: ddpg
num_qvalue_nets: 1     # these three are DDPG's, fixed by DDPGLoss: an override stops (algo=td3 sets them)
policy_delay: 1
policy_noise: 0.0
