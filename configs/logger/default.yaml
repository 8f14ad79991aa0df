# Tensorboard event files under RUN_DIR/tb.
# Every field's default is in pipeline/config.py (LoggerConfig) and `offpolicy train --help`: set here what a deployment changes.
