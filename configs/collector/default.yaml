# TorchRL multiprocess collectors (spawn); each worker extends the shared replay buffer itself.
workers: 2
envs_per_worker: 1     # >1 batches a gymnasium vector env inside one worker
sync: false
frames_per_batch: 200  # per worker, between two learner turns (the rate limiter's tolerance)
backend: process
non_finite: stop       # or drop: NaN/inf transitions are dropped and counted
share_model: true     # the MuJoCo envs of a worker share one MjModel; false if an env changes its model
nice: 0               # worker niceness 0-19: >0 gives the learner's threads precedence
max_worker_restarts: 3 # failures survived by restarting the workers with the current weights
timeout_s: 5.0         # a weight push (or buffer write) taking longer: the worker counts as hung
batch_timeout_s: 60.0  # no batch from any worker for this long: the workers count as hung
