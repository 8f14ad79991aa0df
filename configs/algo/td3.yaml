# TD3 (Fujimoto et al. 2018): twin critics, delayed policy updates, target policy smoothing.
name: td3
lr: 3.0e-4
gamma: 0.99
tau: 0.005
batch_size: 256
width: 256
depth: 2
loss_function: l2   # the papers' squared error (TorchRL's SAC and TD3 default to smooth_l1)
num_qvalue_nets: 2
policy_delay: 2
policy_noise: 0.2
noise_clip: 0.5
exploration_noise: 0.1
