# SAC v1 (Haarnoja et al. 2018): a value network V_ψ with its target, fixed temperature.
# α = 0.2 is the paper's reward scale 5 on most MuJoCo tasks (α = 1 / reward scale).
name: sac_v1
lr: 3.0e-4
gamma: 0.99
tau: 0.005
batch_size: 256
width: 256
depth: 2
loss_function: l2   # the papers' squared error (TorchRL's SAC and TD3 default to smooth_l1)
num_qvalue_nets: 2
alpha_init: 0.2
fixed_alpha: true
