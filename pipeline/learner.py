"""The learner: optimizes any loss of the plug-in contract, ``update(batch)`` once per gradient step.

It knows nothing of the workers: what they act with is ``collectors.publication``'s, a copy of
the loss's ``actor_network_params`` that the learner updates in place.
"""

from __future__ import annotations

import inspect
import logging
import threading

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule, SoftUpdate, ValueEstimators

from collectors.errors import described
from pipeline.config import ConfigError

log = logging.getLogger(__name__)


def build_loss(cls: type[LossModule], actor, qvalue, value=None, **kwargs) -> LossModule:
    """Construct a loss class from the actor and critic(s), TorchRL's or offpolicy's.

    The discount goes through ``make_value_estimator(TD0, gamma=...)``, as TorchRL's losses take
    it. Arguments the class does not accept are dropped (a subclass that forwards ``**kwargs``
    gets them all).
    """
    gamma = kwargs.pop("gamma")
    params = inspect.signature(cls.__init__).parameters
    open_kwargs = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    accepted = {k: v for k, v in kwargs.items() if k in params or open_kwargs}
    args = (actor, qvalue) if value is None else (actor, qvalue, value)
    loss = cls(*args, **accepted)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return loss


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate``, θ⁻ ← (1 − τ) θ⁻ + τ θ, as one ``torch._foreach_lerp_``.

    The (target, source) tensors are gathered on the first step, not walked as TensorDicts at
    every step. They are updated in place by the optimizer and by
    ``load_state_dict``; build the updater after the loss has been moved to its device.
    """

    _pairs: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    def step(self) -> None:
        if self._pairs is None:
            super().step()  # checks that it is initialized and that no target is in a graph
            keys = list(self._sources.keys(True, True))
            self._pairs = (
                [self._targets.get(("target_" + key[0], *key[1:])).data for key in keys],
                [self._sources.get(key).data for key in keys],
            )
            return
        torch._foreach_lerp_(*self._pairs, 1 - self.eps)


def in_layout_of(param: torch.Tensor, grad: torch.Tensor | None) -> torch.Tensor | None:
    """``grad`` with ``param``'s strides, as ``backward()`` would have stored it (autograd's
    gradient layout contract, which ``autograd.grad`` does not apply). Fused Adam (torch 2.14,
    CPU) reads a gradient's memory as if it were laid out like its parameter: TorchRL's vmapped
    critics' transposed weight gradients went to the wrong elements, silently (tests/test_learner.py)."""
    if grad is None or grad.stride() == param.stride():
        return grad
    return torch.empty_like(param).copy_(grad)


def has_targets(loss: LossModule) -> bool:
    """Whether the loss keeps target parameters, the ``target_*_params`` TorchRL's updaters move."""
    return any(name.startswith("target_") and name.endswith("_params") for name, _ in loss.named_children())


class Learner:
    """Adam over every loss parameter and a SoftUpdate of the targets.

    The ``loss_*`` terms are summed and back-propagated once: each term's gradient reaches only
    its own parameters (checked on the first batch), so this equals stepping each term alone.
    Parameters that got no gradient this step (TD3's actor between delayed updates) are skipped
    by Adam. Targets move when the actor moved: every step for SAC, every ``policy_delay`` for TD3.

    Args:
        loss: any TorchRL ``LossModule`` returning ``loss_*`` terms, offpolicy's or TorchRL's.
        lr: Adam's learning rate, for every parameter.
        tau: the soft target update's θ⁻ ← (1 − τ) θ⁻ + τ θ.
        device: where the loss and its batches live.
        compile: ``torch.compile`` the loss and its gradients as one graph (on a GPU, the loss's
            forward: the one graph is measured on the CPU only).
        cuda_graphs: replay the compiled update's kernels as CUDA graphs (``compile`` and a GPU).
        fused: Adam's fused implementation.
    """

    def __init__(
        self,
        loss: LossModule,
        *,
        lr: float,
        tau: float,
        device: torch.device,
        compile: bool = False,
        cuda_graphs: bool = False,
        fused: bool = True,
    ):
        self.loss = loss.to(device)
        self.device = device
        # A loss without target networks (TorchRL's CrossQLoss) has nothing to update.
        self.target_updater = ForeachSoftUpdate(loss, tau=tau) if has_targets(loss) else None
        self.params = [p for p in loss.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=lr, fused=fused)
        self._forward = loss
        self._step = self._loss_and_grads
        if compile:
            # TorchRL wraps every loss's forward in one function, and dynamo keeps 8 compiled
            # versions of a function: a process that compiled more losses (the bench, 12; a
            # learning grid) ran the rest eager, with only a warning.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 256)
            # Inductor's own CPU randn (counter-based, element by element) is slow: the eager
            # generator is called instead (on a GPU, Inductor's fuses into the kernels). On CPU
            # the graph's wrapper is C++, not Python (docs/performance.md has both figures).
            cpu = device.type == "cpu"
            options = {"fallback_random": cpu, "cpp_wrapper": cpu}
            if cuda_graphs:  # the forward's and the backward's kernels replayed as CUDA graphs
                options["triton.cudagraphs"] = True
            if cpu:
                # On the CPU the loss and its gradients compile into one graph (dynamo traces
                # ``autograd.grad`` only when asked to): no autograd engine between a forward
                # and a backward graph, and Inductor fuses across them (docs/performance.md).
                torch._dynamo.config.trace_autograd_ops = True
                self._step = torch.compile(self._loss_and_grads, options=options)
            else:
                self._forward = torch.compile(loss, options=options)
        self.cuda_graphs = compile and cuda_graphs
        self._compiling: threading.Thread | None = None
        self._compiled_ahead = False
        self._compile_failed: BaseException | None = None
        self.updates = 0
        self._actor_term_seen = False
        self._checked_isolation = False

    def compile_ahead(self, batch: TensorDictBase) -> bool:
        """Compile the CPU update on ``batch`` (one like those it will train on) in a thread, while
        the workers start and collect the warm-up frames and the learner has nothing to do.

        Until ``compiled()`` is true no update may run: TorchRL's losses set process-wide modes
        (the exploration type) around their forward, which a trace in another thread would read
        mid-change. The thread only traces and runs the step (loss and gradients, discarded):
        the parameters, the optimizer and the update count are untouched. False, with nothing
        started, when there is nothing to compile ahead (eager, or a GPU learner, whose CUDA graphs
        belong to the thread that records them).
        """
        if not self.compiles_ahead:
            return False
        trial = batch.clone().to(self.device)
        self._compiled_ahead = True
        self._compiling = threading.Thread(target=self._compile, args=(trial,), name="offpolicy-compile", daemon=True)
        self._compiling.start()
        return True

    @property
    def compiles_ahead(self) -> bool:
        """Whether ``compile_ahead`` would start a compilation."""
        return self._step != self._loss_and_grads and self._compiling is None and not self._compiled_ahead

    def _compile(self, batch: TensorDictBase) -> None:
        """Trace and compile every version of the step the loss has (TD3's delayed actor has two):
        called until a call compiles nothing new. The first batch's check comes first: a loss's
        first forward sets attributes that the trace would otherwise guard on unset."""
        counters = torch._dynamo.utils.counters["stats"]
        try:
            if not self._checked_isolation:
                self._check_isolation(batch)
            for _ in range(4):
                graphs = counters["unique_graphs"]
                self._step(batch.clone())
                if counters["unique_graphs"] == graphs:
                    break
        except BaseException as err:  # a missing compiler, an unsupported op: the eager step serves
            self._compile_failed = err

    def compiled(self, timeout: float | None = None) -> bool:
        """Whether no compilation started by ``compile_ahead`` is still running, after waiting up
        to ``timeout`` s for it; when it has failed, the eager step takes over, with a warning."""
        if self._compiling is None:
            return True
        self._compiling.join(timeout)
        if self._compiling.is_alive():
            return False
        self._compiling = None
        if isinstance(self._compile_failed, ConfigError):  # the loss fails on the batch: no run
            raise self._compile_failed
        if self._compile_failed is not None:
            log.warning("compile: the update could not be compiled (%s); it runs eager",
                        described(self._compile_failed))
            self._step, self._compile_failed = self._loss_and_grads, None
        return True

    @property
    def compiled_update(self) -> bool:
        """Whether the step that runs is a compiled one (after ``compiled()``: not a failed one)."""
        return self._step != self._loss_and_grads or self._forward is not self.loss

    def update(self, batch: TensorDictBase) -> TensorDict:
        """One gradient step on ``batch``; returns the detached scalar terms and diagnostics."""
        self.compiled()  # a compilation started ahead: the step waits for it
        batch = batch.to(self.device, non_blocking=True)
        if not self._checked_isolation:
            self._check_isolation(batch)
        if self.cuda_graphs:  # the last update's outputs, read already, may be overwritten
            torch.compiler.cudagraph_mark_step_begin()
        out, grads = self._step(batch)
        for p, grad in zip(self.params, grads):
            p.grad = in_layout_of(p, grad)  # None where the term is absent this step: Adam skips it
        self.optimizer.step()
        actor_stepped = "loss_actor" in out.keys()
        self._actor_term_seen |= actor_stepped
        if self.target_updater is not None and (actor_stepped or not self._actor_term_seen):
            self.target_updater.step()
        self.updates += 1
        return out.select(*[k for k, v in out.items() if v.numel() == 1])

    def _loss_and_grads(self, batch: TensorDictBase) -> tuple[TensorDict, tuple[torch.Tensor | None, ...]]:
        """The loss's detached outputs, and the gradient of the sum of its ``loss_*`` terms for
        each parameter (None for a parameter no term reached)."""
        out = self._forward(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        return out.detach(), torch.autograd.grad(total, self.params, allow_unused=True)

    def _check_isolation(self, batch: TensorDictBase) -> None:
        """Warn when two loss terms send gradients into the same parameter (summing would mix them)."""
        self._checked_isolation = True
        try:
            out = self.loss(batch.clone())
        except Exception as err:  # a plug-in loss that reads keys or shapes this pipeline lacks
            raise ConfigError(
                f"loss: {type(self.loss).__name__} failed on the first batch ({described(err)})"
            ) from None
        params = [p for p in self.loss.parameters() if p.requires_grad]
        owner: dict[int, str] = {}
        for term, value in out.items():
            if not term.startswith("loss_") or not value.requires_grad:
                continue
            grads = torch.autograd.grad(value, params, allow_unused=True, retain_graph=True)
            for p, g in zip(params, grads):
                if g is None or not bool(g.abs().sum() > 0):
                    continue
                if id(p) in owner and owner[id(p)] != term:
                    log.warning(
                        "loss terms %s and %s both send gradients into one parameter; the learner "
                        "sums the terms, so that parameter follows their sum",
                        owner[id(p)],
                        term,
                    )
                    return
                owner[id(p)] = term

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "actor_term_seen": self._actor_term_seen,
        }

    def load_state_dict(self, state: dict) -> None:
        if not (isinstance(state, dict) and isinstance(state.get("loss"), dict) and isinstance(state.get("optimizer"), dict)
                and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state["loss"].items())
                and type(state.get("updates")) is int
                and isinstance(state.get("actor_term_seen"), bool)):
            raise ConfigError("checkpoint: its learner state is not of the form offpolicy writes")
        # A buffer TorchRL's losses register at their first forward (REDQ's target entropy, a
        # None attribute until then) is registered first, so that the strict load finds it.
        own = self.loss.state_dict(keep_vars=True)
        for name, value in state["loss"].items():
            if "." not in name and name not in own and hasattr(self.loss, name) and getattr(self.loss, name) is None:
                delattr(self.loss, name)
                self.loss.register_buffer(name, value.to(self.device))
        self._check_fits(state["loss"])
        try:
            self.loss.load_state_dict(state["loss"])
            self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, ValueError) as err:  # same names, other shapes or parameter groups
            raise ConfigError(f"checkpoint: its learner state does not fit this {type(self.loss).__name__} ({described(err)})") from None
        self.updates = state["updates"]
        self._actor_term_seen = state["actor_term_seen"]

    def _check_fits(self, saved: dict) -> None:
        """The saved loss state has this loss's names and shapes, or the resume stops in one line
        (TensorDictParams' load would broadcast a tensor of another shape, silently)."""
        name = type(self.loss).__name__
        current = self.loss.state_dict()
        lacks, extra = sorted(current.keys() - saved.keys()), sorted(saved.keys() - current.keys())
        if lacks or extra:
            differ = "; it ".join(f"{what} {', '.join(keys[:3])}" for what, keys in (("lacks", lacks), ("has extra", extra)) if keys)
            raise ConfigError(
                f"checkpoint: its loss state does not fit this {name} (it {differ}): it was written by "
                "another loss or offpolicy version; start a new run"
            )
        for key, value in sorted(saved.items()):
            if isinstance(value, torch.Tensor) and value.shape != current[key].shape:
                raise ConfigError(
                    f"checkpoint: its {key} has shape {tuple(value.shape)}, this {name}'s "
                    f"{tuple(current[key].shape)}: it was written for other network sizes; start a new run"
                )


def check_writes_priority(loss: LossModule, batch: TensorDictBase) -> None:
    """Prioritized replay reads each sampled transition's ``td_error`` (TorchRL's priority key)
    off the batch after the loss: a loss that writes none would leave every priority at its
    first value, silently. One forward on ``batch`` tells, before any worker starts."""
    key = getattr(getattr(loss, "tensor_keys", None), "priority", "td_error")
    trial = batch.clone().to(next(loss.parameters()).device)
    with torch.random.fork_rng(devices=[]):
        try:
            loss(trial)
        except Exception as err:
            raise ConfigError(f"loss: {type(loss).__name__} failed on a trial batch ({described(err)})") from None
    if key not in trial.keys(include_nested=True):
        raise ConfigError(f"replay.prioritized: {type(loss).__name__} writes no {key!r} into its batch, "
                          "so the priorities would never change; use a loss that does, or replay.prioritized=false")


def inductor_cache_dir() -> str:
    """Where Inductor keeps its compiled kernels and graphs between runs
    (``TORCHINDUCTOR_CACHE_DIR``). A cache entry is keyed by the graph, the options and the torch
    version: after an upgrade or a change of the loss it is missed, never reused wrongly."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    return cache_dir()
