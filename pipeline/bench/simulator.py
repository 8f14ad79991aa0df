"""``offpolicy bench --parts simulator``: raw gymnasium steps/s of the env in one process,
random actions, and with several processes at once; and the fresh processes other parts measure in.

A light module (gymnasium and mujoco only), so that the processes spawned to step the env at the same
time start in a second, without torch.
"""

from __future__ import annotations

import multiprocessing
import time
from queue import Empty

from collectors.mujoco_log import gym_make


def simulate(env_id: str, seconds: float, barrier=None) -> tuple[int, float, float]:
    """Steps of the raw env in ``seconds``, random actions, resets included: (steps, wall
    seconds, CPU seconds of this process). With a ``barrier``, the clock starts when every
    party has built its env."""
    env = gym_make(env_id)
    env.reset(seed=0)
    actions = [env.action_space.sample() for _ in range(1000)]
    if barrier is not None:
        barrier.wait()
    steps, start, cpu = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        steps += len(actions)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()
    return steps, wall, cpu


def simulator_limit(env_id: str, seconds: float = 3.0) -> float:
    """Raw ``env.step`` calls per second in this process, resets included."""
    steps, wall, _ = simulate(env_id, seconds)
    return steps / wall


def _simulate_into(queue, env_id: str, seconds: float, barrier) -> None:
    steps, wall, _ = simulate(env_id, seconds, barrier)
    queue.put(steps / wall)


def in_fresh_processes(target, args: tuple, what: str, processes: int = 1) -> list:
    """What ``target(queue, *args)`` puts into its queue, in each of ``processes`` spawned
    processes: fresh interpreters, as the workers are, started at once. A process that exits
    without a result is a one-line error naming ``what`` it ran, not a wait."""
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=target, args=(queue, *args), daemon=True) for _ in range(processes)]
    for proc in procs:
        proc.start()
    results: list = []
    try:
        while len(results) < processes:
            try:
                results.append(queue.get(timeout=1.0))
            except Empty:
                dead = [proc.exitcode for proc in procs if proc.exitcode not in (None, 0)]
                if dead or all(proc.exitcode == 0 for proc in procs) and queue.empty():
                    raise RuntimeError(f"{what}: a process exited with code {dead[0] if dead else 0} "
                                       "and no result") from None
        return results
    finally:
        for proc in procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
                proc.join()


def simulate_together(env_id: str, processes: int, seconds: float) -> float:
    """Total raw steps/s of ``processes`` simulators stepping at the same time: the most that
    many workers could reach on the machine: two simulators at once need not step twice as fast
    as one, when the cores share caches or a hypervisor's time."""
    barrier = multiprocessing.get_context("spawn").Barrier(processes)
    return sum(in_fresh_processes(_simulate_into, (env_id, seconds, barrier), f"a {env_id} simulator", processes))
