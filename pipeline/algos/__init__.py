"""The algorithms, one module each, registered once: adding one is a new module (its config
dataclass, an ``Algorithm`` subclass and ``register(...)``) and its line below, or a
``register`` call from the user's own code before ``train``."""

from pipeline.algos.base import ALGORITHMS, AlgoConfig, Algorithm, readers, register
from pipeline.algos import sac, td3, ddpg  # noqa: F401, E402  (each registers itself: the order of --help)

#: the names of the algorithms the bench's learner rows and the learning grid run
BENCHMARKED = tuple(name for name, a in ALGORITHMS.items() if a.benchmarked)

__all__ = ["ALGORITHMS", "AlgoConfig", "Algorithm", "BENCHMARKED", "readers", "register"]
