# LazyMemmapStorage under RUN_DIR/buffer: the data lives on disk, shared by the workers.
capacity: 1000000
sample_ahead: 8        # batches one sample of the buffer gathers for the learner, handed out in turn
n_step: 1              # >1: n-step returns, made in each worker per env
prioritized: false     # prioritized replay: the learner owns the priorities
alpha: 0.6
beta: 0.4              # annealed to 1 at total_frames
eps: 1.0e-6
