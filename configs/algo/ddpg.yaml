# DDPG (Lillicrap et al. 2015): one critic, target actor and critic, an actor step every update.
name: ddpg
lr: 3.0e-4
gamma: 0.99
tau: 0.005
batch_size: 256
width: 256
depth: 2
loss_function: l2   # the papers' squared error (TorchRL's SAC and TD3 default to smooth_l1)
num_qvalue_nets: 1     # these three are DDPG's, fixed by DDPGLoss: an override stops (algo=td3 sets them)
policy_delay: 1
policy_noise: 0.0
exploration_noise: 0.1
ou_noise: false        # true: Ornstein-Uhlenbeck noise, as in the paper
