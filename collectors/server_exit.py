"""Imported by the fork server alone (``collectors.warm.PRELOAD``), never by the learner or a
worker: the server's exit, once the learner has gone, skips the interpreter's teardown.

With torch loaded, freeing every module takes the server 1–2 s of CPU after the learner has
exited, holding the learner's stderr open all that time. The server has nothing to flush: it
only forks. Its forked workers leave through ``os._exit`` and never run ``atexit``.
"""

import atexit
import os

atexit.register(os._exit, 0)
