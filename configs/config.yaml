# offpolicy train: the embedded default job, SAC on Pendulum-v1 with 2 workers, a few minutes on 2 cores.
# Every field is documented in pipeline/config.py (TrainConfig) and by `offpolicy train --help`.
defaults:
  - algo: sac
  - collector: default
  - replay: default
  - logger: default
  - ray: default
  - _self_

env: Pendulum-v1          # any gymnasium id with a Box action space
seed: 0
total_frames: 12000       # the papers' MuJoCo runs use 1e6
init_random_frames: 1000  # the papers use 1e4 for MuJoCo; Pendulum learns from 1e3
utd_ratio: 1.0            # seed: one update per environment step
publish_every: 100
eval_every: 3000
eval_episodes: 5
checkpoint_every: 10000
run_dir: ""
resume: ""
loss: ""
loss_kwargs: {}
device: auto
compile: false
cuda_graphs: false       # with compile=true on a GPU: the update's kernels replayed as CUDA graphs
threads: 0               # learner threads; 0: all it had (TorchRL's rule, cores - workers, was 18-26% slower at UTD 1)
