# TorchRL multiprocess collectors (spawn); each worker extends the shared replay buffer itself.
# Every field's default is in pipeline/config.py (CollectorConfig) and `offpolicy train --help`: set here what a deployment changes.
