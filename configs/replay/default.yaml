# LazyMemmapStorage under RUN_DIR/buffer: the data lives on disk, shared by the workers.
capacity: 1000000
sample_ahead: 8        # batches one sample of the buffer gathers for the learner, handed out in turn
