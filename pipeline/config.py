"""The run's configuration: a typed schema, composed by Hydra, one-line errors.

The defaults live in one place, the dataclasses below: every field carries its value and its
documentation (the ``doc`` metadata, which ``offpolicy train --help`` prints). Each algorithm
has its own ``algo.*`` dataclass (``pipeline.algos``), so that a field it does not read is
refused. Hydra's ConfigStore holds them as the groups' options, one ``algo`` option a registered
algorithm; ``configs/config.yaml`` only chooses the options, and a YAML file under
``configs/<group>/`` adds one. Then come the ``key=value`` overrides of the command line.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import sysconfig
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import yaml
from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from collectors.errors import ConfigError
from collectors.guard import NON_FINITE_MODES
from collectors.warm import START_METHODS
from pipeline.algos import ALGORITHMS, AlgoConfig, readers
from pipeline.fields import doc
from pipeline.machine import CORES_PER_WORKER, ENVS_PER_WORKER, choose_defaults

#: configs/ beside the packages in a source checkout; pipeline/configs/ in an installed wheel.
CONFIG_DIR = next(
    d for d in (Path(__file__).resolve().parent / "configs", Path(__file__).resolve().parent.parent / "configs") if d.is_dir()
)
#: Where offpolicy's own packages are (a checkout, or site-packages).
OWN_PACKAGES = Path(__file__).resolve().parent.parent
BACKENDS = ("process", "ray")


@dataclass
class CollectorConfig:
    workers: int = doc(f"collector worker processes; 0: one per {CORES_PER_WORKER} cores, at least one (pipeline/machine.py says why)", 0)
    envs_per_worker: int = doc(f"environments batched inside each worker (gymnasium vector env); 0: {ENVS_PER_WORKER} "
                               "(pipeline/machine.py says why)", 0)
    sync: bool = doc("wait for every worker each iteration (true) or take batches as they come", False)
    frames_per_batch: int = doc("frames each worker collects between two learner turns (a multiple of envs_per_worker)", 256)
    backend: str = doc("process (TorchRL multiprocess collectors) or ray (the same collectors as Ray actors)", "process")
    start_method: str = doc(
        "how process workers start: forkserver (forked from one server that imported torch and the envs "
        "once: well under a second a worker) or spawn (a fresh interpreter each, seconds of imports)", "forkserver"
    )
    non_finite: str = doc("a NaN/inf observation or reward: stop the run, or drop and count the transition", "stop")
    nice: int = doc(
        "niceness of the worker processes, 0-19 (process backend): above 0, the learner's threads take "
        "precedence when the machine is busy", 0
    )
    share_model: bool = doc(
        "the MuJoCo envs of a worker share one MjModel, each with its own MjData (a fifth less CPU a frame "
        "at 256 envs); false for envs that change their model while they run", True
    )
    max_worker_restarts: int = doc("worker failures survived (the workers restart); one more stops the run", 3)
    timeout_s: float = doc("seconds a weight push (or a buffer write) may take before the worker counts as hung", 5.0)
    batch_timeout_s: float = doc("seconds the learner waits for any batch before the workers count as hung", 60.0)


@dataclass
class ReplayConfig:
    capacity: int = doc("replay buffer capacity |D| in transitions", 1_000_000)
    sample_ahead: int = doc(
        "batches the learner's one sample of the buffer gathers, handed out in turn (each still uniform "
        "over the buffer; one gather for several batches costs less than a gather each)", 8
    )
    n_step: int = doc(
        "steps each stored transition spans: the discounted rewards of up to n steps, then the "
        "observation n steps on (fewer where the episode ends), bootstrapped with gamma^k", 1
    )
    prioritized: bool = doc("prioritized replay (Schaul et al. 2016): sample in proportion to (|td_error| + eps)^alpha", False)
    alpha: float = doc("prioritized replay: how much the priorities count (0: uniform)", 0.6)
    beta: float = doc("prioritized replay: the importance weights' exponent at the start, annealed to 1 at total_frames", 0.4)
    eps: float = doc("prioritized replay: added to every |td_error|, so that no transition has priority 0", 1e-6)


@dataclass
class RayConfig:
    address: str = doc("a running Ray cluster to join (auto, or host:port); empty starts a local one", "")
    num_cpus: int = doc("CPUs of the local Ray instance; 0 means collector.workers × ray.cpus_per_worker", 0)
    cpus_per_worker: float = doc("CPUs Ray reserves for each collector actor", 1.0)


@dataclass
class LoggerConfig:
    log_every: int = doc("frames between two tensorboard writes of training scalars", 1000)
    progress: bool = doc("show the progress bar", True)
    video: bool = doc(
        "log one episode of each evaluation to tensorboard as a video (160 × 160, every 4th step, at most 100 "
        "frames; needs the video extra and, for MuJoCo, EGL or OSMesa)", False
    )


@dataclass
class TrainConfig:
    # Typed by compose() as the chosen algorithm's own dataclass (an AlgoConfig): a YAML option
    # under configs/algo/ may hold any of its fields.
    algo: Any = doc("algorithm hyperparameters (group algo: offpolicy train --help lists the algorithms)", factory=dict)
    collector: CollectorConfig = doc("data collection (group collector)", factory=CollectorConfig)
    replay: ReplayConfig = doc("replay buffer (group replay)", factory=ReplayConfig)
    logger: LoggerConfig = doc("logging (group logger)", factory=LoggerConfig)
    ray: RayConfig = doc("the Ray backend, collector.backend=ray (group ray)", factory=RayConfig)
    env: str = doc("gymnasium environment id with a Box action space", "Pendulum-v1")
    env_kwargs: dict = doc(
        "keyword arguments of the env's constructor, as gymnasium.make(env, **env_kwargs) takes them "
        "(+env_kwargs.NAME=VALUE); the workers, the evaluation and a trained policy's export all make the env with them",
        factory=dict,
    )
    seed: int = doc("random seed of the learner, workers and evaluation", 0)
    total_frames: int = doc("environment frames to collect", 12_000)
    init_random_frames: int = doc("uniform random frames before learning starts", 1_000)
    utd_ratio: float = doc("updates per collected frame, held by the rate limiter", 1.0)
    publish_every: int = doc("updates between two weight publications to the workers", 100)
    eval_every: int = doc("frames between two deterministic evaluations", 3_000)
    eval_episodes: int = doc(
        "episodes per evaluation, run side by side in one vector env, from the same seeds at every evaluation "
        "(10, as the published curves; the standard error of their mean is reported beside it)", 10
    )
    checkpoint_every: int = doc("frames between two checkpoints (one is always written at the end)", 10_000)
    run_dir: str = doc("output folder; empty means runs/<algo>-<env>-<time>", "")
    resume: str = doc("a run folder to continue from its latest checkpoint", "")
    loss: str = doc("custom loss class 'package.module:Class' (a torchrl LossModule)", "")
    loss_kwargs: dict = doc("keyword arguments for the custom loss class", factory=dict)
    device: str = doc("learner device: auto (cuda when present), cpu or cuda", "auto")
    compile: Optional[bool] = doc(
        "torch.compile the update (on a CPU, the loss and its gradients as one graph; on a GPU, the loss forward); "
        "null: on a CPU learner when the run's updates pay for it twice over (about 22,000 with Inductor's cache cold, "
        "4,800 when the same update was compiled before)", None
    )
    cuda_graphs: bool = doc(
        "with compile=true on a GPU: replay the update's forward and backward kernels as CUDA graphs "
        "(Inductor's cudagraph trees)", False
    )
    preset: str = doc(
        "the env's settings for this algorithm, configs/presets/<algo>/<env>.yaml, where the runs found better ones "
        "than the algorithm's own: auto applies the one there is (each of its values can still be set), none leaves them", "auto"
    )
    threads: int = doc("torch threads of the learner; 0: measured while it runs, 1 or as many as the process had, whichever updates faster (a GPU learner keeps the process's)", 0)


_GROUPS = {
    "collector": CollectorConfig,
    "replay": ReplayConfig,
    "logger": LoggerConfig,
    "ray": RayConfig,
}


def field_docs(cls: type = TrainConfig, prefix: str = "") -> list[tuple[str, Any, str]]:
    """(dotted name, default, doc) of every leaf field, for ``--help``; an ``algo.*`` field that
    not every algorithm has names those that have it."""
    rows = []
    for f in dataclasses.fields(cls):
        if cls is TrainConfig and f.name == "algo":
            rows += _algo_field_docs()
        elif cls is TrainConfig and f.name in _GROUPS:
            rows += field_docs(_GROUPS[f.name], f"{f.name}.")
        else:
            rows.append((prefix + f.name, _default(f), f.metadata["doc"]))
    return rows


def _default(f: dataclasses.Field) -> Any:
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


def _algo_field_docs() -> list[tuple[str, Any, str]]:
    shared = [f.name for f in dataclasses.fields(AlgoConfig)]
    rows = [(f"algo.{f.name}", _default(f), f.metadata["doc"]) for f in dataclasses.fields(AlgoConfig)]
    seen = set(shared)
    for algorithm in ALGORITHMS.values():
        for f in dataclasses.fields(algorithm.config):
            if f.name not in seen:
                seen.add(f.name)
                rows.append((f"algo.{f.name}", _default(f), f"{f.metadata['doc']} (algo={', '.join(readers(f.name))})"))
    return rows


def _store() -> None:
    """The dataclasses' defaults as Hydra's config nodes: the schema and each group's options,
    one ``algo`` option a registered algorithm (stored at each compose: one may be registered
    between two)."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    store.store(name="schema", node=TrainConfig)
    for name, algorithm in ALGORITHMS.items():
        store.store(group="algo", name=name, node=algorithm.node())
    for group, cls in _GROUPS.items():
        store.store(group=group, name="default", node=cls)


def compose(overrides: list[str], base: Path | None = None) -> TrainConfig:
    """The defaults and configs/config.yaml's choices (or a run's saved config.yaml), then
    overrides, then the machine's choices for what is left at 0 or null; validated. The
    returned config's ``machine_choice`` says what the machine chose (empty: nothing)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import HydraException

    _store()
    schema = OmegaConf.structured(TrainConfig)
    chosen = [AlgoConfig.name, *(o.partition("=")[2] for o in overrides if o.partition("=")[0] == "algo")][-1]
    if base is None and chosen in ALGORITHMS:  # before Hydra, whose message names no algo
        _check_read(chosen, overrides)
    try:
        if base is None:
            # The algo.* values go over the chosen algorithm's typed node, after Hydra: an
            # option from configs/algo/ reaches Hydra untyped, holding only the fields it sets.
            fields = [o for o in overrides if o.lstrip("+").startswith("algo.")]
            with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
                cfg = hydra_compose("config", overrides=[_added(o) for o in overrides if o not in fields])
            cfg = OmegaConf.merge(schema, cfg)
            cfg.algo = _typed_algo(cfg.algo)
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([o.lstrip("+") for o in fields]))
            cfg, preset_choice = _with_preset(cfg, overrides)
        else:
            try:
                loaded = OmegaConf.load(base)
            except (OSError, yaml.YAMLError) as err:
                raise ConfigError(f"resume: {str(base)!r} does not read ({type(err).__name__})") from None
            saved = OmegaConf.merge(schema, loaded)
            saved.algo = _typed_algo(saved.algo, saved=True)
            _check_read(saved.algo.name, overrides)
            _check_saved_imports(saved, base, overrides)
            cfg = OmegaConf.merge(saved, OmegaConf.from_dotlist(_plain(overrides)))
            _check_buffer_settings_kept(saved, cfg)
        config: TrainConfig = OmegaConf.to_object(cfg)
        # not a field: said by train() at start-up, after the checks, not saved with the config
        config.machine_choice = choose_defaults(config, _on_cuda(config.device))
        config.preset_choice = preset_choice if base is None else ""
    except HydraException as err:
        if isinstance(err.__cause__, OmegaConfBaseException):  # a value the schema refuses
            raise ConfigError(_omegaconf_message(err.__cause__)) from None
        raise ConfigError(_hydra_message(err)) from None
    except OmegaConfBaseException as err:
        raise ConfigError(_omegaconf_message(err)) from None
    validate(config)
    return config


def _typed_algo(node, saved: bool = False):
    """The ``algo`` node as its algorithm's own dataclass, its defaults under the given values.
    A field it lacks is refused, except in a saved config, where a field of another algorithm
    (written by a version whose configs held every algorithm's fields) was never read: dropped."""
    values = OmegaConf.to_container(node) if isinstance(node, DictConfig) else {}
    name = values.get("name", AlgoConfig.name)
    if name not in ALGORITHMS:
        raise ConfigError(f"algo.name: {name!r} is not one of {', '.join(ALGORITHMS)}")
    algorithm = ALGORITHMS[name]
    given = OmegaConf.get_type(node)
    if dataclasses.is_dataclass(given) and given is not algorithm.config:
        option = next((a for a, spec in ALGORITHMS.items() if spec.config is given), given.__name__)
        raise ConfigError(f"algo.name: {name!r} over the fields of algo={option}; choose the algorithm with algo={name}")
    own = {f.name for f in dataclasses.fields(algorithm.config)}
    for key in values.keys() - own:
        if not (saved and readers(key)):
            read_by = readers(key)
            raise ConfigError(f"algo.{key}: algo={name} does not read it"
                              + (f" (read by algo={', '.join(read_by)})" if read_by else ""))
    return OmegaConf.merge(OmegaConf.structured(algorithm.node()), {k: v for k, v in values.items() if k in own})


PRESETS = CONFIG_DIR / "presets"
PRESET_MODES = ("auto", "none")


def preset_path(algo: str, env: str) -> Path:
    return PRESETS / algo / f"{env}.yaml"


def _with_preset(cfg, overrides: list[str]):
    """``cfg`` with its env's preset for its algorithm under the values the command line gave,
    and the line that says so (empty: none applied). A preset file holds ``settings`` (dotted
    keys and values) and ``source`` (the runs that chose them)."""
    if cfg.preset not in PRESET_MODES:
        raise ConfigError(f"preset: {cfg.preset!r} is not supported; accepted: {', '.join(PRESET_MODES)}")
    path = preset_path(cfg.algo.name, cfg.env)
    if cfg.preset == "none" or not path.is_file():
        return cfg, ""
    try:
        preset = OmegaConf.load(path)
        settings, source = dict(preset.settings), str(preset.source)
    except Exception as err:  # a file that does not read or lacks its keys
        raise ConfigError(f"preset: {path} does not read as a preset ({type(err).__name__}: {err})") from None
    given = {o.lstrip("+").partition("=")[0] for o in overrides}
    applied = {key: value for key, value in settings.items() if key not in given}
    try:
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{k}={v}" for k, v in applied.items() if not _opens(k)]))
        for key, value in applied.items():
            if _opens(key):  # a constructor's keyword argument, which the schema cannot list
                with open_dict(cfg[key.partition(".")[0]]):
                    OmegaConf.update(cfg, key, value, merge=True)
    except OmegaConfBaseException as err:
        raise ConfigError(f"preset: {path}: {_omegaconf_message(err)}") from None
    shown = path.relative_to(CONFIG_DIR.parent) if path.is_relative_to(CONFIG_DIR.parent) else path
    line = (f"preset for {cfg.env} ({shown}, from {source}): {dotlist(applied)} "
            "(each can be set on the command line; preset=none leaves them)")
    return cfg, line


def dotlist(settings: dict) -> str:
    """``settings`` as the command line would give them: one word each."""
    def word(v) -> str:
        if isinstance(v, bool):
            return str(v).lower()
        if OmegaConf.is_list(v) or isinstance(v, list):
            return "[" + ",".join(word(x) for x in v) + "]"
        return str(v)
    return " ".join(f"{k}={word(v)}" for k, v in settings.items())


def presets() -> list[tuple[str, str, dict]]:
    """Every preset there is: (algo, env, settings)."""
    return [(path.parent.name, path.stem, dict(OmegaConf.load(path).settings)) for path in sorted(PRESETS.glob("*/*.yaml"))]


def _check_read(algo: str, overrides: list[str]) -> None:
    """An override of another algorithm's ``algo.*`` field, refused by this one's schema, is
    said with the algorithms that read it (Hydra's own message names neither)."""
    own = {f.name for f in dataclasses.fields(ALGORITHMS[algo].config)}
    for o in overrides:
        key = o.partition("=")[0].lstrip("+~")
        name = key.removeprefix("algo.")
        if name != key and name not in own and readers(name):
            raise ConfigError(f"{key}: algo={algo} does not read it (read by algo={', '.join(readers(name))})")


def _module_of(key: str, value: str) -> str:
    """The module a ``loss`` ('package.module:Class') or an ``env`` ('package.module:Id') imports; "" for none."""
    return value.partition(":")[0] if key == "loss" else value.rpartition(":")[0]


def saved_imports(saved) -> dict[str, str]:
    """The code a run's config names, by field: a custom ``loss`` and an env registered by
    ``module:Id`` are imported to be built."""
    return {key: value for key, value in (("loss", saved.loss), ("env", saved.env)) if _module_of(key, value)}


def _installed(module: str) -> bool:
    """Whether ``module``'s top-level package is found (not run) where pip installs, or in the
    standard library: not in the working directory, a run folder or another path entry."""
    try:
        spec = importlib.util.find_spec(module.partition(".")[0])
    except (ImportError, ValueError):
        return False
    if spec is None:
        return False
    if spec.origin in ("built-in", "frozen"):
        return True
    places = [p for p in [spec.origin, *(spec.submodule_search_locations or [])] if p]
    roots = [Path(sysconfig.get_path(name)).resolve() for name in ("purelib", "platlib", "stdlib", "platstdlib")]
    roots += [OWN_PACKAGES / package for package in ("pipeline", "losses", "collectors")]  # offpolicy's own
    return bool(places) and all(any(Path(p).resolve().is_relative_to(root) for root in roots) for p in places)


def _check_saved_imports(saved, base: Path, overrides: list[str]) -> None:
    """A run folder is data, never code: a module its config.yaml names that is not an installed
    package (``torchrl.objectives`` is) is imported only where the command line names it too
    (``resume=R loss=pkg.mod:Cls``), so that a crafted or downloaded folder cannot make ``eval``
    or ``resume=`` run a module shipped beside it."""
    given = {o.partition("=")[0].lstrip("+~") for o in overrides}
    for key, value in saved_imports(saved).items():
        module = _module_of(key, value)
        if key not in given and not _installed(module):
            raise ConfigError(f"{key}: {str(base)!r} names {value!r}, whose module {module!r} is not an installed "
                              f"package; give {key}={value} to import it")


def _check_buffer_settings_kept(saved, cfg) -> None:
    """A resume keeps what the stored transitions were made with: the env and its arguments, the
    discount inside n-step returns, and the exponent and offset inside the stored priorities."""
    held = {"env": "transitions", "env_kwargs": "transitions"}
    if saved.replay.n_step > 1:
        held["algo.gamma"] = "returns"
    if saved.replay.prioritized:
        held.update({"replay.alpha": "priorities", "replay.eps": "priorities"})
    for key, what in held.items():
        before, after = OmegaConf.select(saved, key), OmegaConf.select(cfg, key)
        if before != after:
            raise ConfigError(f"{key}: the run's buffer holds {what} made with {before}; resume keeps it (got {after})")


#: The fields that hold any keys (a constructor's keyword arguments): ``env_kwargs.NAME=VALUE``
#: adds NAME, with or without Hydra's ``+``.
OPEN_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.type == "dict")


def _opens(key: str) -> bool:
    """Whether ``key`` names a key of an open field (``env_kwargs.NAME``)."""
    return key.partition(".")[0] in OPEN_FIELDS and "." in key


def _added(override: str) -> str:
    """``override``, as Hydra's add-or-set (``++``) where it sets a key of an open field."""
    return f"++{override.lstrip('+')}" if _opens(override.lstrip("+").partition("=")[0]) else override


def _plain(overrides: list[str]) -> list[str]:
    """On resume the groups are already resolved: ``algo=td3`` makes no sense there."""
    for o in overrides:
        if o.split("=", 1)[0] in ("algo", "collector", "replay", "logger", "ray"):
            raise ConfigError(f"{o.split('=', 1)[0]}: a resumed run keeps its configuration group")
    return overrides


def _omegaconf_message(err: OmegaConfBaseException) -> str:
    key = getattr(err, "full_key", None) or ""
    return f"{key}: {str(err).splitlines()[0]}" if key else str(err).splitlines()[0]


def _hydra_message(err: Exception) -> str:
    text = str(err).splitlines()[0]
    if "Could not find 'algo/" in text or "In 'config': Could not find" in text:
        return f"algo: unknown value; accepted: {', '.join(ALGORITHMS)}"
    if "Could not override" in text or "Key '" in text:
        return f"unknown config key: {text}"
    return text


def validate(c: TrainConfig) -> None:
    """Checks no type system does: ranges, choices, consistency. Raises ConfigError."""
    _check_sizes(c)
    _check_learner(c)
    _check_collection(c)
    _check_device_and_loss(c)


def _check_sizes(c: TrainConfig) -> None:
    """The algo is known; sizes, rates and periods are positive; some update runs."""
    a = c.algo
    if a.name not in ALGORITHMS:
        raise ConfigError(f"algo.name: {a.name!r} is not one of {', '.join(ALGORITHMS)}")
    a.validate()
    positive = {
        "total_frames": c.total_frames,
        "collector.workers": c.collector.workers,
        "collector.envs_per_worker": c.collector.envs_per_worker,
        "collector.frames_per_batch": c.collector.frames_per_batch,
        "replay.capacity": c.replay.capacity,
        "replay.sample_ahead": c.replay.sample_ahead,
        "publish_every": c.publish_every,
        "eval_every": c.eval_every,
        "eval_episodes": c.eval_episodes,
        "checkpoint_every": c.checkpoint_every,
        "logger.log_every": c.logger.log_every,
        "utd_ratio": c.utd_ratio,
        "collector.timeout_s": c.collector.timeout_s,
        "collector.batch_timeout_s": c.collector.batch_timeout_s,
        "ray.cpus_per_worker": c.ray.cpus_per_worker,
    }
    for name, value in positive.items():
        if not 0 < value < float("inf"):
            raise ConfigError(f"{name}: must be > 0 and finite, got {value}")
    learning_starts = max(c.init_random_frames, a.batch_size)
    if learning_starts >= c.total_frames:
        raise ConfigError(
            f"total_frames: {c.total_frames} is not past learning's start at {learning_starts} frames "
            f"(init_random_frames={c.init_random_frames}, algo.batch_size={a.batch_size}): no update would run"
        )


def _check_learner(c: TrainConfig) -> None:
    """The learner's settings: loss arguments, compilation, threads."""
    if c.loss_kwargs and not c.loss:
        raise ConfigError("loss_kwargs: set without loss=, whose constructor they are for")
    if c.cuda_graphs and not c.compile:
        raise ConfigError("cuda_graphs: needs compile=true (the graphs are Inductor's)")
    if c.cuda_graphs and not _on_cuda(c.device):
        raise ConfigError(f"cuda_graphs: needs the learner on a CUDA device, and device={c.device!r} is the CPU here")
    if c.threads < 0:
        raise ConfigError(f"threads: must be >= 0, got {c.threads}")


def _check_collection(c: TrainConfig) -> None:
    """The workers, the replay buffer and the backend."""
    a = c.algo
    if c.collector.non_finite not in NON_FINITE_MODES:
        raise ConfigError(
            f"collector.non_finite: {c.collector.non_finite!r}; accepted: {', '.join(NON_FINITE_MODES)}"
        )
    if not 0 <= c.collector.nice <= 19:
        raise ConfigError(f"collector.nice: must be in [0, 19], got {c.collector.nice}")
    if c.collector.max_worker_restarts < 0:
        raise ConfigError(f"collector.max_worker_restarts: must be >= 0, got {c.collector.max_worker_restarts}")
    if not 0 <= c.seed < 2**31:  # numpy takes < 2**32; the workers' and evaluation's seeds add offsets
        raise ConfigError(f"seed: must be in [0, 2**31), got {c.seed}")
    if c.replay.n_step < 1:
        raise ConfigError(f"replay.n_step: must be >= 1, got {c.replay.n_step}")
    if not 0 <= c.replay.alpha < float("inf"):
        raise ConfigError(f"replay.alpha: must be >= 0 and finite, got {c.replay.alpha}")
    if not 0 <= c.replay.beta <= 1:
        raise ConfigError(f"replay.beta: must be in [0, 1], got {c.replay.beta}")
    if not 0 < c.replay.eps < float("inf"):
        raise ConfigError(f"replay.eps: must be > 0 and finite, got {c.replay.eps}")
    if c.init_random_frames < 0:
        raise ConfigError(f"init_random_frames: must be >= 0, got {c.init_random_frames}")
    if a.batch_size > c.replay.capacity:
        raise ConfigError(
            f"algo.batch_size: {a.batch_size} is larger than the replay buffer (replay.capacity={c.replay.capacity})"
        )
    if c.collector.start_method not in START_METHODS:
        raise ConfigError(f"collector.start_method: {c.collector.start_method!r} is not supported; accepted: "
                          f"{', '.join(START_METHODS)}")
    if c.collector.backend not in BACKENDS:
        raise ConfigError(f"collector.backend: {c.collector.backend!r} is not supported; accepted: {', '.join(BACKENDS)}")
    if c.collector.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ConfigError("collector.backend: ray needs Ray: pip install 'ray>=2.40,<3'")
    if c.ray.num_cpus < 0:
        raise ConfigError(f"ray.num_cpus: must be >= 0, got {c.ray.num_cpus}")
    if c.collector.frames_per_batch % c.collector.envs_per_worker:
        raise ConfigError(
            f"collector.frames_per_batch: {c.collector.frames_per_batch} is not a multiple of "
            f"collector.envs_per_worker={c.collector.envs_per_worker}"
        )


def _check_device_and_loss(c: TrainConfig) -> None:
    """The device exists; a custom loss imports and fits the algo's policy."""
    a = c.algo
    if c.device not in ("auto", "cpu", "cuda") and not c.device.startswith("cuda:"):
        raise ConfigError(f"device: {c.device!r}; accepted: auto, cpu, cuda, cuda:N")
    if c.device.startswith("cuda"):
        _check_cuda(c.device)
    if c.loss:
        cls = load_loss_class(c.loss)
        if ALGORITHMS[a.name].stochastic and _deterministic(cls):
            raise ConfigError(
                f"loss: {cls.__name__} trains a deterministic policy, and algo={a.name} builds a stochastic "
                f"(tanh-normal) one: add algo=td3 or algo=ddpg"
            )


def _deterministic(cls: type) -> bool:
    """A loss of a deterministic policy μ(s): given SAC's tanh-normal actor it would train the
    actor's mode while the workers explore by sampling it."""
    import torchrl.objectives as trl

    return issubclass(cls, (trl.DDPGLoss, trl.TD3Loss, trl.TD3BCLoss))  # offpolicy's subclass TorchRL's


def _on_cuda(device: str) -> bool:
    """Whether the learner's ``device`` setting puts it on a GPU here."""
    import torch

    return device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())


def _check_cuda(device: str) -> None:
    """A CUDA device torch cannot reach fails here in one line, not in the first ``.to()``."""
    import torch

    index = device.partition(":")[2]
    if index and not index.isdigit():
        raise ConfigError(f"device: {device!r}; accepted: auto, cpu, cuda, cuda:N")
    if not torch.cuda.is_available():
        raise ConfigError(f"device: {device!r}, but torch {torch.__version__} sees no CUDA device (device=auto takes the CPU)")
    if index and int(index) >= torch.cuda.device_count():
        raise ConfigError(f"device: {device!r}, but torch sees {torch.cuda.device_count()} CUDA device(s)")


def load_loss_class(spec: str) -> type:
    """Import 'package.module:Class' and check that it is a TorchRL LossModule."""
    from torchrl.objectives import LossModule

    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ConfigError(f"loss: {spec!r} is not of the form 'package.module:Class'")
    try:
        cls = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"loss: cannot import {spec!r} ({type(err).__name__}: {err})") from None
    if not (isinstance(cls, type) and issubclass(cls, LossModule)):
        raise ConfigError(f"loss: {spec!r} is not a torchrl.objectives.LossModule subclass")
    return cls
