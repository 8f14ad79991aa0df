# collector.backend=ray: the collectors run as Ray actors (pip install 'offpolicy[ray]').
address: ""          # "" starts a local Ray instance; "auto" (or host:port) joins a running cluster
num_cpus: 0          # CPUs of the local instance; 0 means collector.workers × cpus_per_worker
cpus_per_worker: 1.0 # CPUs Ray reserves for each collector actor
