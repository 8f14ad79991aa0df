# LazyMemmapStorage under RUN_DIR/buffer: the data lives on disk, shared by the workers.
# Every field's default is in pipeline/config.py (ReplayConfig) and `offpolicy train --help`: set here what a deployment changes.
