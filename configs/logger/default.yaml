# Tensorboard event files under RUN_DIR/tb.
log_every: 1000
progress: true
