"""The benchmarks: ``offpolicy bench`` (cli.py, one module a part over measure.py's timing and
report) and ``offpolicy learning`` (learning.py, the learning grid).

Nothing is imported here: the simulator's spawned processes import this package on their way to
simulator.py, and start without torch.
"""
