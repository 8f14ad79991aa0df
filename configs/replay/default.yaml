# LazyMemmapStorage under RUN_DIR/buffer: the data lives on disk, shared by the workers.
capacity: 1000000
