# SAC v2 (Haarnoja et al. 2019): twin critics, learned temperature. The recommended hyperparameters (Haarnoja et al. 2019, table 1).
name: sac
lr: 3.0e-4
gamma: 0.99
tau: 0.005
batch_size: 256
width: 256
depth: 2
loss_function: l2   # the papers' squared error (TorchRL's SAC and TD3 default to smooth_l1)
num_qvalue_nets: 2
alpha_init: 1.0
fixed_alpha: false
target_entropy: null   # −dim(A)
