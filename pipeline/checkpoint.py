"""Checkpoints that are data, not code: verified before use, written so a kill leaves the last one.

A checkpoint is a folder ``step-N`` holding ``state.pt`` (tensors and plain values only, loaded
with ``weights_only=True``), the replay buffer as raw arrays with a JSON schema (``buffer/``),
and ``MANIFEST.json``, the size and sha256 of every other file, written last. It is written
into a temporary folder and renamed: a kill at any moment leaves the previous one intact.

Run folders travel between people and machines, so what is read back is untrusted input:
nothing is unpickled (TorchRL's ``rb.loads`` unpickles ``prefetch.pkl``; it is not used), a
checkpoint whose files do not match its manifest is skipped for the one before, and one that
holds a file offpolicy does not write, or a ``state.pt`` that needs more than the safe
unpickler, is refused outright (``UnsafeCheckpoint``): a tampered folder is not loaded at all.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import os
import pickle
import random
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer

MANIFEST = "MANIFEST.json"
FORMAT = 1
BUFFER_META = "buffer/buffer.json"
STATE = "state.pt"
#: The dtypes a buffer leaf may have on disk; anything else was not written by offpolicy.
DTYPES = {str(d).removeprefix("torch."): d for d in (
    torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.bool,
    torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64,
)}
_LEAF_FILE = re.compile(r"buffer/leaf-\d+\.bin")
PRIORITIES = "buffer/priorities.bin"
_CHUNK = 1 << 22
log = logging.getLogger(__name__)


class CheckpointError(Exception):
    """A checkpoint that is damaged or incomplete: the one before it is used instead."""


class UnsafeCheckpoint(Exception):
    """A checkpoint holding what offpolicy never writes (a foreign file, a pickled object):
    the run folder is refused, not loaded from an older checkpoint."""


@dataclass
class Checkpoint:
    """A verified checkpoint: its folder, its state, and its buffer's schema (None: empty)."""

    path: Path
    state: dict
    buffer: dict | None


def rng_state() -> dict:
    """Every generator a run draws from, as tensors and plain values (``weights_only`` loads
    them). On a GPU the learner's noise comes from CUDA's, read only once CUDA is in use: a CPU
    run on a GPU machine starts no CUDA context for it."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "python": random.getstate(),
    }
    if torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")  # absent when saved without CUDA
    if cuda is not None and torch.cuda.is_initialized() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)
    np.random.set_state(_numpy_state(state["numpy"]))
    random.setstate(state["python"])


def _numpy_state(saved: dict) -> tuple:
    """NumPy's legacy generator state from its checkpointed form (``rng_state``)."""
    return saved["kind"], saved["keys"].numpy().astype(np.uint32), saved["pos"], saved["has_gauss"], saved["gauss"]


class _HashedWriter:
    """Writes files under a checkpoint folder, remembering each one's size and sha256."""

    def __init__(self, root: Path):
        self.root, self.files = root, {}

    def write(self, name: str, chunks) -> None:
        path = self.root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        digest, size = hashlib.sha256(), 0
        with open(path, "wb") as file:
            for chunk in chunks:
                chunk = memoryview(chunk).cast("B")  # bytes, whatever the array's shape
                digest.update(chunk)
                file.write(chunk)
                size += chunk.nbytes
            file.flush()
            os.fsync(file.fileno())
        self.files[name] = {"size": size, "sha256": digest.hexdigest()}


def _buffer_files(out: _HashedWriter, replay_buffer: ReplayBuffer) -> None:
    """The stored rows of every key as raw little-endian arrays, and their schema in JSON."""
    storage = replay_buffer.storage
    length = len(storage)
    leaves = []
    for i, (key, tensor) in enumerate(storage._storage.items(include_nested=True, leaves_only=True)):
        rows = tensor[:length].as_subclass(torch.Tensor).contiguous()
        name = f"buffer/leaf-{i}.bin"
        out.write(name, [rows.view(torch.uint8).numpy().data] if rows.numel() else [])
        leaves.append({"key": list(key) if isinstance(key, tuple) else [key], "file": name,
                       "dtype": str(rows.dtype).removeprefix("torch."), "shape": list(rows.shape[1:])})
    meta = {"len": length, "capacity": storage.max_size, "cursor": int(replay_buffer._writer._cursor), "write_count": int(replay_buffer.write_count),
            "n_step": replay_buffer.n_step, "leaves": leaves}
    sampler = getattr(replay_buffer, "_prioritized_sampler", None)
    if sampler is not None:
        # As the tree stands: frames written since the last sample are marked by the next one, in
        # this run as in its resume, after the updates of the batches drawn ahead land (marking
        # them here would let those updates give new frames the priorities of the rows they replaced).
        tree = torch.as_tensor(sampler._sum_tree[torch.arange(length)], dtype=torch.float64)
        out.write(PRIORITIES, [tree.numpy().data])
        top = sampler._max_priority[0]
        meta["priorities"] = {"max": None if top is None else float(top), "marked": replay_buffer._prioritized_sampler_write_count}
    out.write(BUFFER_META, [json.dumps(meta, indent=1).encode()])


class Checkpointer:
    """Saves ``state.pt`` (learner, counters, RNG) and the replay buffer under ``root/step-N``;
    the last ``keep`` are kept."""

    def __init__(self, root: Path, keep: int = 2):
        self.root = root
        self.keep = keep

    def save(self, frames: int, state: dict, replay_buffer: ReplayBuffer) -> Path:
        self.root.mkdir(parents=True, exist_ok=True)
        final = self.root / f"step-{frames:012d}"
        tmp = self.root / f".tmp-{final.name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        out = _HashedWriter(tmp)
        data = io.BytesIO()
        torch.save({**state, "rng": rng_state()}, data)
        out.write(STATE, [data.getbuffer()])
        if len(replay_buffer):  # an empty storage is not initialized yet: it has no keys to write
            _buffer_files(out, replay_buffer)
        out.write(MANIFEST, [json.dumps({"format": FORMAT, "frames": frames, "files": out.files}, indent=1).encode()])
        for folder in (tmp / "buffer", tmp):
            if folder.exists():
                _fsync_dir(folder)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        _fsync_dir(self.root)
        self._prune()
        return final

    def complete(self) -> list[Path]:
        """The checkpoints that hold a manifest, oldest first (not yet verified)."""
        return [p for p in self._folders() if (p / MANIFEST).exists()]

    def latest(self) -> Path | None:
        done = self.complete()
        return done[-1] if done else None

    def load_latest(self, with_buffer: bool = True) -> Checkpoint:
        """The newest checkpoint that verifies, with its state; for ``eval`` (``with_buffer``
        false) the buffer's files are not read. A damaged one is skipped for the one before,
        with one warning naming the file; ``UnsafeCheckpoint`` refuses the folder."""
        for path in reversed(self._folders()):
            try:
                return verified(path, with_buffer)
            except CheckpointError as err:
                log.warning("checkpoint %s is damaged (%s); taking the one before", path, err)
        raise FileNotFoundError(f"no checkpoint under {self.root} verifies")

    def _folders(self) -> list[Path]:
        return sorted(p for p in self.root.glob("step-*") if p.is_dir()) if self.root.exists() else []

    def _prune(self) -> None:
        for old in self._folders()[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        for stale in self.root.glob(".tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)


def verified(path: Path, with_buffer: bool = True) -> Checkpoint:
    """``path`` checked against its manifest (every file listed, present, of its size and
    hash; nothing else there), then its state loaded without running code."""
    files = _manifest(path)
    present = {p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_symlink() or not p.is_dir()}
    foreign = sorted(present - set(files) - {MANIFEST}) or sorted(p for p in present if (path / p).is_symlink())
    if foreign:
        raise UnsafeCheckpoint(f"checkpoint {path} holds {foreign[0]}, a file offpolicy does not write: "
                               "the run folder is refused, nothing in it is loaded")
    if STATE not in files:
        raise CheckpointError(f"{MANIFEST} lists no {STATE}")
    for name in sorted(files) if with_buffer else [STATE]:
        _check_file(path, name, files[name])
    state = _load_state_file(path / STATE, path)
    buffer = None
    if BUFFER_META in files and with_buffer:
        buffer = _buffer_schema(path, files)
    return Checkpoint(path, state, buffer)


def load_state(path: Path) -> dict:
    """The state of checkpoint ``path`` once it verifies (for tests and tools)."""
    return verified(path, with_buffer=False).state


def _manifest(path: Path) -> dict:
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        raise CheckpointError(f"no {MANIFEST}") from None
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{MANIFEST} does not parse: {err}") from None
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or not isinstance(files, dict):
        raise CheckpointError(f"{MANIFEST} is not a format-{FORMAT} manifest")
    for name, entry in files.items():
        if name not in (STATE, BUFFER_META, PRIORITIES) and not _LEAF_FILE.fullmatch(name):
            raise UnsafeCheckpoint(f"checkpoint {path}: {MANIFEST} lists {name!r}, a file offpolicy does not write: "
                                   "the run folder is refused, nothing in it is loaded")
        if not (isinstance(entry, dict) and isinstance(entry.get("size"), int) and isinstance(entry.get("sha256"), str)):
            raise CheckpointError(f"{MANIFEST} has a bad entry for {name}")
    return files


def _check_file(path: Path, name: str, entry: dict) -> None:
    file = path / name
    try:
        size = file.stat().st_size
    except FileNotFoundError:
        raise CheckpointError(f"{name} is missing") from None
    if size != entry["size"]:
        raise CheckpointError(f"{name} has {size} bytes, its manifest says {entry['size']}")
    digest = hashlib.sha256()
    with open(file, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    if digest.hexdigest() != entry["sha256"]:
        raise CheckpointError(f"{name} does not match its sha256")


def _load_state_file(file: Path, path: Path) -> dict:
    """On the CPU whatever device saved it: a checkpoint from a GPU run loads on a machine
    without one, and ``load_state_dict`` copies it onto the learner's device."""
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        named = re.search(r"GLOBAL ([\w.]+)", str(err))
        what = f"it asks for {named.group(1)}" if named else "a pickled object"
        raise UnsafeCheckpoint(f"checkpoint {path}: {STATE} holds more than tensors and plain values ({what}): "
                               "the run folder is refused, nothing in it is loaded") from None
    except Exception as err:  # a file that matches its hash yet does not load: written by something else
        raise CheckpointError(f"{STATE} does not load ({type(err).__name__})") from None
    if not isinstance(state, dict) or not {"learner", "progress", "rng"} <= set(state):
        raise CheckpointError(f"{STATE} lacks the learner, progress or rng state")
    if not _rng_fits(state["rng"]):  # skipped like a damaged checkpoint, not a traceback midway
        raise CheckpointError(f"{STATE}'s rng state is not of the form offpolicy writes")
    return state


def _rng_fits(rng) -> bool:
    """Whether each generator's saved state sets, tried on a fresh generator of its kind. The
    learner's state and the counters are checked by what applies them (``Learner.load_state_dict``,
    ``Progress.from_state``)."""
    try:
        torch.Generator().set_state(rng["torch"])
        np.random.RandomState().set_state(_numpy_state(rng["numpy"]))
        random.Random().setstate(rng["python"])
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError):
        return False
    return True


def _buffer_schema(path: Path, files: dict) -> dict:
    """``buffer/buffer.json``, checked against the files it names and their sizes."""
    try:
        meta = json.loads((path / BUFFER_META).read_text())
        length, capacity, cursor = meta["len"], meta["capacity"], meta["cursor"]
        written, leaves = meta["write_count"], meta["leaves"]
        if not all(isinstance(v, int) and v >= 0 for v in (length, capacity, cursor, written)) or not (
            length <= capacity and cursor < capacity and written >= length
        ):
            raise ValueError("bad counters")
        for leaf in leaves:
            shape, dtype = leaf["shape"], DTYPES[leaf["dtype"]]
            if leaf["file"] not in files or not all(isinstance(d, int) and d >= 0 for d in shape) or not (
                leaf["key"] and all(isinstance(k, str) for k in leaf["key"])
            ):
                raise ValueError(f"bad leaf {leaf}")
            if files[leaf["file"]]["size"] != length * math.prod(shape) * dtype.itemsize:
                raise ValueError(f"{leaf['file']} does not hold {length} rows of {shape} {leaf['dtype']}")
        if not (isinstance(meta.get("n_step", 1), int) and meta.get("n_step", 1) >= 1):
            raise ValueError("bad n_step")
        priorities = meta.get("priorities")
        if priorities is not None:
            top, marked = priorities["max"], priorities["marked"]
            if PRIORITIES not in files or files[PRIORITIES]["size"] != 8 * length or not (
                isinstance(marked, int) and 0 <= marked <= written
                and (top is None or isinstance(top, (int, float)) and 0 <= top < math.inf)
            ):
                raise ValueError("bad priorities")
            tree = np.fromfile(path / PRIORITIES, dtype=np.float64)
            if not (np.isfinite(tree).all() and (tree >= 0).all()):
                raise ValueError(f"{PRIORITIES} holds negative or non-finite priorities")
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{BUFFER_META} is not a buffer schema ({type(err).__name__}: {err})") from None
    return meta


def restore_buffer(checkpoint: Checkpoint, replay_buffer: ReplayBuffer) -> None:
    """Write the checkpoint's rows into ``replay_buffer`` (empty, of the checkpoint's capacity),
    with its cursor and write count, so the run goes on writing where the checkpointed one would."""
    meta = checkpoint.buffer
    if meta is None or not meta["len"]:
        return
    length = meta["len"]
    rows = TensorDict(batch_size=[length])
    for leaf in meta["leaves"]:
        rows.set(tuple(leaf["key"]), read_leaf(checkpoint, tuple(leaf["key"])))
    replay_buffer.storage.set(torch.arange(length), rows)
    replay_buffer._writer._cursor = meta["cursor"]
    replay_buffer._writer._write_count = meta["write_count"]
    sampler = getattr(replay_buffer, "_prioritized_sampler", None)
    if sampler is not None and "priorities" in meta:
        tree = torch.from_numpy(np.fromfile(checkpoint.path / PRIORITIES, dtype=np.float64))
        slots = torch.nonzero(tree > 0).squeeze(-1)  # a slot never marked stays out of both trees
        sampler._sum_tree[slots] = tree[slots].float()
        sampler._min_tree[slots] = tree[slots].float()
        top = meta["priorities"]["max"]
        sampler._max_priority = (None, None) if top is None else (torch.tensor(top), None)
        replay_buffer._prioritized_sampler_write_count = meta["priorities"]["marked"]


def read_leaf(checkpoint: Checkpoint, key: tuple[str, ...]) -> torch.Tensor | None:
    """One key's stored rows of a checkpoint loaded with its buffer (verified), None if the
    buffer holds no such key."""
    meta = checkpoint.buffer
    leaf = next((leaf for leaf in (meta or {}).get("leaves", ()) if tuple(leaf["key"]) == key), None)
    if leaf is None:
        return None
    data = np.fromfile(checkpoint.path / leaf["file"], dtype=np.uint8)
    return torch.from_numpy(data).view(DTYPES[leaf["dtype"]]).reshape(meta["len"], *leaf["shape"])


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
