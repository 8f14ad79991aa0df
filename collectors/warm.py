"""Workers forked from a warm process instead of spawned cold.

A spawned worker is a fresh interpreter that imports torch, tensordict, torchrl, gymnasium and
MuJoCo before it steps an env: seconds of CPU each, paid again at every restart. With
``multiprocessing``'s fork server the imports are paid once, by one server process, and every
worker is a ``fork()`` of it. TorchRL's collectors take the start method that is set globally
(``torchrl._utils._get_default_mp_start_method``), so a run runs inside ``start_method``.

Why a fork of the server is safe: the server is itself a fresh interpreter, started by ``exec``
from the learner, not a fork of it. It inherits none of the learner's threads, CUDA state or
tensors, and it only imports modules (none of those below starts a thread:
``tests/test_startup.py`` checks it) before it forks. What a worker needs from the learner (the
policy, the buffer's shared storages) still reaches it pickled, as with spawn.

What changes for the guarantees, as workers are the server's children, not the learner's:
- a worker dies with the learner: the server exits when the learner's end of its pipe closes
  (the learner's exit, SIGKILL included), and each worker asks Linux for SIGKILL when its own
  parent, the server, dies (``collectors.guard.die_with_parent``);
- the learner still sees each worker's exit at once: the server reports every child's exit
  status to the learner through the process's sentinel, so ``Process.exitcode`` and
  ``is_alive()`` read as for a child;
- the server is restarted by ``multiprocessing`` when it has died, so a restart after a failure
  always finds one.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from multiprocessing import forkserver

#: The modules a worker runs on, imported once by the fork server.
PRELOAD = [
    "torch",
    "tensordict",
    "torchrl.collectors",
    "torchrl.envs",
    "gymnasium",
    "mujoco",
    "gymnasium.envs.mujoco.mujoco_env",
    "collectors.envs",
    "collectors.nstep",
    "collectors.rate_limiter",
    "collectors.replay",
    "collectors.supervisor",
    "collectors.exploration",
    "losses.networks",
    "collectors.server_exit",
]

START_METHODS = ("forkserver", "spawn")
#: What the command line of a spawned worker, and of the fork server and every worker it forked, holds.
SPAWNED, SERVER = "multiprocessing.spawn import spawn_main", "multiprocessing.forkserver import main"


def warm_up(start: str) -> int:
    """Start the fork server with ``PRELOAD`` imported, when ``start`` is "forkserver"; returns
    the pid of the process that will fork the workers (the learner's own for "spawn").

    It returns at once: the server imports in the background while the learner builds its
    networks and buffer. A server started earlier in this process is reused: each worker it
    forks still takes the learner's ``sys.path`` and working directory of the moment
    (``multiprocessing`` sends them with the worker), and its environment variables too
    (``collectors.envs.WorkerSpec.environ``), as a spawned worker would.
    """
    if start != "forkserver":
        return os.getpid()
    # "__main__": the user's script, imported once by the server as a spawned worker would
    # import it (under ``if __name__ == "__main__":`` its training does not run there)
    forkserver.set_forkserver_preload(PRELOAD + ["__main__"])
    forkserver.ensure_running()
    return forkserver._forkserver._forkserver_pid


def wait_ready(start: str) -> None:
    """Return once the fork server has finished its imports, by forking one process that does
    nothing.

    A worker's ``Process.start()`` blocks until the server forks it; a signal that cuts that wait
    leaves a child the learner never heard of, which fails on the learner's semaphores once the
    learner has gone. Waited for here, the imports leave no such window for a worker.
    """
    if start == "forkserver":
        probe = multiprocessing.get_context("forkserver").Process(target=os.getpid, daemon=True)
        probe.start()
        probe.join()


@contextlib.contextmanager
def start_method(start: str):
    """The global start method set to ``start`` for a run (TorchRL starts its workers with it,
    and multiprocessing refuses a lock made in another context), then set back: a user's own
    ``multiprocessing`` is left as it found it."""
    previous = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method(start, force=True)
    try:
        yield
    finally:
        multiprocessing.set_start_method(previous, force=True)


def is_worker(command: str, parent_command: str) -> bool:
    """Whether a process of command line ``command``, child of one of ``parent_command``, is a
    worker: spawned, or forked by the fork server (whose command line it carries, under the
    server's own)."""
    return SPAWNED in command or (SERVER in command and SERVER in parent_command)


def worker_pids(learner: int) -> list[int]:
    """The pids of the workers under process ``learner``, read from ``/proc`` (the fork server
    and multiprocessing's resource tracker are not workers)."""
    parents, commands = {}, {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as stat:
                parents[int(entry.name)] = int(stat.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry.name}/cmdline", "rb") as cmdline:
                commands[int(entry.name)] = cmdline.read().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError, IndexError):  # gone since the listing
            continue
    under, found = [learner], []
    while under:
        pid = under.pop()
        children = [child for child, parent in parents.items() if parent == pid]
        under += children
        found += [child for child in children if is_worker(commands.get(child, ""), commands.get(pid, ""))]
    return found
