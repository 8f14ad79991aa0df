algo:
  name: sac
  lr: 0.0003
  gamma: 0.99
  tau: 0.005
  batch_size: 256
  width: 256
  depth: 2
  loss_function: l2
  num_qvalue_nets: 2
  alpha_init: 1.0
  fixed_alpha: false
  target_entropy: null
  policy_delay: 2
  policy_noise: 0.2
  noise_clip: 0.5
  exploration_noise: 0.1
  ou_noise: false
collector:
  workers: 2
  envs_per_worker: 1
  sync: false
  frames_per_batch: 200
  backend: process
  non_finite: stop
  nice: 0
  share_model: true
  max_worker_restarts: 3
  timeout_s: 5.0
  batch_timeout_s: 60.0
replay:
  capacity: 1000000
  sample_ahead: 8
logger:
  log_every: 1000
  progress: false
ray:
  address: ''
  num_cpus: 0
  cpus_per_worker: 1.0
env: HalfCheetah-v5
seed: 2
total_frames: 100000
init_random_frames: 10000
utd_ratio: 1.0
publish_every: 100
eval_every: 10000
eval_episodes: 10
checkpoint_every: 20000
run_dir: /work/main/runs/learning-hc/HalfCheetah-v5/sac-seed2
resume: ''
loss: ''
loss_kwargs: {}
device: auto
compile: false
cuda_graphs: false
threads: 0
