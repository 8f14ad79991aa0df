# collector.backend=ray: the collectors run as Ray actors (pip install 'offpolicy[ray]').
# Every field's default is in pipeline/config.py (RayConfig) and `offpolicy train --help`: set here what a deployment changes.
