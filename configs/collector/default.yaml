# TorchRL multiprocess collectors (spawn); each worker extends the shared replay buffer itself.
workers: 2
envs_per_worker: 1     # >1 batches a gymnasium vector env inside one worker
sync: false
frames_per_batch: 200  # per worker, between two learner turns (the rate limiter's tolerance)
backend: process
