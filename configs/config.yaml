# offpolicy train: the embedded default job, SAC on Pendulum-v1 with 2 workers, a few minutes on 2 cores.
# Every field, with its default, is in pipeline/config.py (TrainConfig) and `offpolicy train --help`.
defaults:
  - algo: sac
  - collector: default
  - replay: default
  - logger: default
  - ray: default
  - _self_
