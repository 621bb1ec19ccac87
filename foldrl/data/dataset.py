"""The on-disk fold dataset: a TorchRL ``LazyMemmapStorage`` plus a metadata file.

Layout of a dataset directory::

    metadata.json     settings (env, bins, policy, seed, size), versions per session, counters
    storage/          the LazyMemmapStorage (memory-mapped tensors + storage_metadata.json)

One record per transition (keys):

    pixels uint8[H,W,3], fabric_mask bool[H,W]          observation before the fold
    action float32[4]                                    (row, col, angle rad, distance m)
    rotation_index int64[1], scale_index int64[1]        the bins the policy used (-1: none)
    fold_count int64[1]                                  folds since the last reset
    next/pixels, next/fabric_mask, next/fold_status      observation after the fold, FoldStatus
    checksum int64[1]                                    BLAKE2b (8 bytes) of the fields above
    index int64                                          the transition's position (TorchRL's buffer writes it)

Integrity: training and evaluation open a dataset read-only (copy-on-write memory maps: nothing
they do reaches the files). Every open checks each data file's size against the storage's own
record of shapes and dtypes, refusing a truncated or over-long file by name, and verifies every
committed transition's checksum; damaged transitions are named by index and either stop the run
or, with ``damaged="skip"``, are left out of training. Nothing is ever padded or rewritten except
by collection appending.

Crash safety: rows are written into the memory map first, then the storage length is committed
with an atomic file replace. A process killed at any point leaves every committed transition
intact and at most one uncommitted row, which the next session overwrites: nothing is lost or
duplicated. Settings are fixed at creation; opening with other settings is refused.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import platform
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.checkpointers import TensorStorageCheckpointer
from torchrl.data.replay_buffers.samplers import PrioritizedSampler

from envs import FoldStatus

UNUSABLE_STATUSES = (FoldStatus.SIM_UNSTABLE, FoldStatus.ROBOT_ERROR, FoldStatus.ABORTED)

__all__ = ["FoldDataset", "DatasetSettingsError", "DatasetDamagedError", "RECORD_KEYS", "DAMAGED_CHOICES",
           "check_coverage_power", "dataset_paths", "describe_differences", "software_versions", "transition_checksums"]

FORMAT_VERSION = 2  # 2: a checksum per transition
RECORD_KEYS = (
    "pixels",
    "fabric_mask",
    "action",
    "rotation_index",
    "scale_index",
    "fold_count",
    ("next", "pixels"),
    ("next", "fabric_mask"),
    ("next", "fold_status"),
)


DAMAGED_CHOICES = ("stop", "skip")


def check_coverage_power(power: float) -> None:
    """Refuse a sampling power that gives no distribution (negative, infinite or not a number)."""
    if not (power >= 0 and math.isfinite(power)):
        raise ValueError(f"coverage_power must be a finite number >= 0, got {power!r}")


class DatasetSettingsError(ValueError):
    """The dataset on disk was made with other settings than the ones asked for."""


class DatasetDamagedError(ValueError):
    """A data file of the dataset has the wrong size, or transitions fail their checksum."""


def transition_checksums(records: TensorDictBase) -> torch.Tensor:
    """One BLAKE2b digest (8 bytes, as int64) per transition of ``records`` ``[N]``, over the bytes of
    every field of ``RECORD_KEYS`` in that order."""
    fields = [records.get(k).contiguous().view(len(records), -1).view(torch.uint8).numpy() for k in RECORD_KEYS]
    out = torch.empty(len(records), 1, dtype=torch.int64)
    for i in range(len(records)):
        h = hashlib.blake2b(digest_size=8)
        for f in fields:
            h.update(f[i])
        out[i, 0] = int.from_bytes(h.digest(), "little", signed=True)
    return out


def _check_file_sizes(storage_dir: Path) -> None:
    """Refuse a storage whose ``*.memmap`` files are not the size its ``meta.json`` files record."""
    for meta_file in sorted(storage_dir.rglob("meta.json")):
        try:
            meta = json.loads(meta_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise DatasetDamagedError(
                f"the dataset at {storage_dir.parent} cannot be opened: its storage's index file {meta_file} is empty "
                f"or cut short ({type(err).__name__}); the transitions' data files (*.memmap) are untouched"
            ) from None
        for key, entry in meta.items():
            if not (isinstance(entry, dict) and "shape" in entry and "dtype" in entry):
                continue
            file = meta_file.parent / f"{key}.memmap"
            dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."), None)
            if not isinstance(dtype, torch.dtype):
                raise DatasetDamagedError(f"{meta_file} records an unknown dtype {entry['dtype']!r} for {key}")
            expected = math.prod(entry["shape"]) * dtype.itemsize
            if not file.exists():
                raise DatasetDamagedError(f"{file} is missing (expected {expected} bytes)")
            found = file.stat().st_size
            if found != expected:
                raise DatasetDamagedError(
                    f"{file} has {found} bytes, expected {expected} ({entry['shape']} x {dtype}); the file was cut "
                    "short or grown outside foldrl, and is left as it is"
                )


def _atomic_write_json(path: Path, payload: Any) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=2, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class _AtomicCheckpointer(TensorStorageCheckpointer):
    """TorchRL's storage checkpointer, with the length file written atomically, and written alone once
    the storage's memory maps live in the dataset: appended transitions are already in those files,
    so a commit is the new length. TorchRL's dump rewrites every ``meta.json`` of the memory-mapped
    tensordict in place each time; a collection killed during that rewrite left an empty
    ``meta.json`` and a dataset that could not be opened."""

    def dumps(self, storage, path):
        path = Path(path)
        data = storage._storage if storage.initialized else None
        in_place = (
            is_tensor_collection(data)
            and not self._save_hooks
            and data.is_memmap()
            and data.saved_path
            and Path(data.saved_path).absolute() == path.absolute()
            and (path / "meta.json").exists()
        )
        if not in_place:
            return super().dumps(storage, path)
        self._write_metadata(path, {}, is_pytree=False, length=storage._len)

    @staticmethod
    def _write_metadata(path, metadata, *, is_pytree, length):
        _atomic_write_json(Path(path) / "storage_metadata.json", {"metadata": metadata, "is_pytree": is_pytree, "len": length})


def software_versions() -> dict[str, str]:
    import numpy
    import tensordict
    import torchrl

    import foldrl

    return {
        "foldrl": foldrl.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "numpy": numpy.__version__,
    }


def describe_differences(old: dict, new: dict, prefix: str = "", names: tuple[str, str] = ("dataset has", "asked for")) -> list[str]:
    """One line per key (nested keys dotted) whose value differs between ``old`` (the dataset's) and
    ``new``; ``names`` introduce the two values."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "<missing>"), new.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += describe_differences(a, b, f"{prefix}{key}.", names)
        elif a != b:
            out.append(f"{prefix}{key}: {names[0]} {a!r}, {names[1]} {b!r}")
    return out


def dataset_paths(spec: str | Path) -> list[str]:
    """The dataset folders of a ``--dataset`` value: one path, or several separated by commas."""
    paths = [p.strip() for p in str(spec).split(",")]
    if not all(paths):
        raise ValueError(f"dataset {str(spec)!r} names an empty path; separate dataset folders with single commas")
    return paths


class FoldDataset:
    """A fold dataset directory: create it, reopen it to resume, append transitions, sample."""

    def __init__(self, path: Path, metadata: dict, storage, *, writable: bool = True) -> None:
        self.path = path
        self.metadata = metadata
        self.storage = storage
        self.writable = writable
        self.skipped = torch.zeros(0, dtype=torch.int64)  # damaged transitions left out (damaged="skip")
        if not writable:
            self.replay_buffer = None
            return
        # the replay buffer installs its checkpointer on the storage: it must be the atomic one
        self.replay_buffer = TensorDictReplayBuffer(storage=storage, checkpointer=_AtomicCheckpointer())
        if len(storage):
            writer_state = self.replay_buffer.writer.state_dict()
            writer_state.update(_cursor=len(storage), _write_count=len(storage))
            self.replay_buffer.writer.load_state_dict(writer_state)

    # ------------------------------------------------------------------ opening
    @classmethod
    def open_or_create(cls, path: str | Path, settings: dict) -> "FoldDataset":
        """Open the dataset at ``path`` if it exists (settings must match exactly), else create it."""
        path = Path(path)
        settings = json.loads(json.dumps(settings))  # normalise tuples etc. as stored on disk
        if "size" not in settings or not isinstance(settings["size"], int) or settings["size"] < 1:
            raise ValueError(f"dataset settings need an int 'size' >= 1, got {settings.get('size')!r}")
        if path.exists() and not path.is_dir():
            raise NotADirectoryError(f"{path} is a file, not a dataset folder; choose another output folder")
        if (path / "metadata.json").exists():
            dataset = cls.open(path, writable=True)
            diff = describe_differences(dataset.metadata["settings"], settings)
            if diff:
                raise DatasetSettingsError(
                    f"refusing to append to the dataset at {path}: it was made with other settings:\n  "
                    + "\n  ".join(diff)
                    + "\nUse another output directory, or the dataset's own settings."
                )
            return dataset
        if path.exists() and any(path.iterdir()):
            raise FileExistsError(f"{path} exists and is not a fold dataset (no metadata.json); refusing to write there")
        path.mkdir(parents=True, exist_ok=True)
        metadata = {
            "format_version": FORMAT_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "settings": settings,
            "sessions": [],
            "counters": {},
        }
        _atomic_write_json(path / "metadata.json", metadata)
        storage = cls._make_storage(path, settings["size"])
        return cls(path, metadata, storage)

    @classmethod
    def open(cls, path: str | Path, *, writable: bool = False, damaged: str = "stop") -> "FoldDataset":
        """Open the dataset at ``path``: read-only unless ``writable`` (collection appending).
        ``damaged``: ``"stop"`` refuses a dataset with transitions that fail their checksum;
        ``"skip"`` opens it and leaves them out of :meth:`usable` (read-only only)."""
        path = Path(path)
        if damaged not in DAMAGED_CHOICES:
            raise ValueError(f"damaged must be one of {DAMAGED_CHOICES}, got {damaged!r}")
        meta_file = path / "metadata.json"
        if not meta_file.exists():
            raise FileNotFoundError(f"no fold dataset at {path} (missing {meta_file.name})")
        try:
            metadata = json.loads(meta_file.read_text())
            size = int(metadata["settings"]["size"])
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as err:
            raise DatasetDamagedError(f"{meta_file} cannot be read as a fold dataset's metadata "
                                      f"({type(err).__name__}: {err})") from None
        if metadata.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path} has dataset format {metadata.get('format_version')!r}, this code reads "
                             f"{FORMAT_VERSION} (format 2 added a checksum per transition); collect it again")
        storage_dir = path / "storage"
        length = 0
        if (storage_dir / "storage_metadata.json").exists():
            try:
                length = int(json.loads((storage_dir / "storage_metadata.json").read_text())["len"])
            except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as err:
                raise DatasetDamagedError(
                    f"the dataset at {path} cannot be opened: {storage_dir / 'storage_metadata.json'} is empty or cut "
                    f"short ({type(err).__name__}); the transitions' data files (*.memmap) are untouched"
                ) from None
            if not 0 <= length <= size:
                raise DatasetDamagedError(f"{storage_dir / 'storage_metadata.json'} records {length} transitions, "
                                          f"outside the dataset's size {size}")
        if length:
            _check_file_sizes(storage_dir)
        if writable:
            storage = cls._make_storage(path, size)
            if length:
                storage.loads(storage_dir)
        elif length:
            storage = TensorStorage(TensorDict.load_memmap(storage_dir, mode="r")[:length])
        else:
            storage = LazyTensorStorage(1)
        dataset = cls(path, metadata, storage, writable=writable)
        bad = dataset.damaged_transitions()
        if bad and (writable or damaged == "stop"):
            shown = ", ".join(map(str, bad[:20])) + (f" and {len(bad) - 20} more" if len(bad) > 20 else "")
            raise DatasetDamagedError(
                f"{len(bad)} of {length} transitions of {path} fail their checksum: {shown}"
                + ("" if writable else "; to train on the others, set the training setting damaged=skip")
            )
        dataset.skipped = torch.tensor(bad, dtype=torch.int64)
        return dataset

    @classmethod
    def open_many(cls, spec: str | Path, *, damaged: str = "stop") -> "FoldDataset":
        """The dataset at ``spec``, or the datasets of a comma-separated ``spec`` read as one (read-only,
        copied into memory, transitions in the order named): more folds of the same kind for training.
        They must share every setting but the seed and the size (env, bins, policy, reset, soft-reset
        interval); the union's settings list the seeds and name the parts (``parts``)."""
        paths = dataset_paths(spec)
        resolved = [Path(p).resolve() for p in paths]
        twice = [p for p, r in zip(paths, resolved) if resolved.count(r) > 1]
        if twice:
            raise ValueError(f"dataset {twice[0]} is named twice; its transitions would count double")
        datasets = [cls.open(p, damaged=damaged) for p in paths]
        if len(datasets) == 1:
            return datasets[0]
        first = datasets[0]

        def kind(settings: dict) -> dict:
            return {k: v for k, v in settings.items() if k not in ("seed", "size")}

        for d in datasets[1:]:
            diff = describe_differences(kind(first.metadata["settings"]), kind(d.metadata["settings"]),
                                        names=(f"{first.path.name} has", f"{d.path.name} has"))
            if diff:
                raise DatasetSettingsError(f"cannot train on {d.path} beside {first.path}: they were collected with "
                                           f"other settings ({'; '.join(diff)})")
        empty = [str(d.path) for d in datasets if not len(d)]
        if empty:
            raise ValueError(f"the dataset at {empty[0]} holds no transitions")
        data = torch.cat([d.storage[: len(d)] for d in datasets])
        data["index"] = torch.arange(len(data))  # each record's position in the union (in memory; the files keep theirs)
        settings = {**first.metadata["settings"], "size": len(data),
                    "seed": [d.metadata["settings"]["seed"] for d in datasets], "parts": paths}
        counters = sum((Counter(d.metadata.get("counters", {})) for d in datasets), Counter())
        union = cls(Path(",".join(paths)), {"settings": settings, "counters": dict(counters)}, TensorStorage(data),
                    writable=False)
        starts = [0, *itertools.accumulate(len(d) for d in datasets)]
        union.skipped = torch.cat([d.skipped + start for d, start in zip(datasets, starts)])
        return union

    @staticmethod
    def _make_storage(path: Path, size: int) -> LazyMemmapStorage:
        storage = LazyMemmapStorage(size, scratch_dir=path / "storage", existsok=True, auto_cleanup=False)
        storage.checkpointer = _AtomicCheckpointer()  # for loads() before the replay buffer exists
        return storage

    # ------------------------------------------------------------------ contents
    def __len__(self) -> int:
        return len(self.storage)

    @property
    def size(self) -> int:
        return int(self.metadata["settings"]["size"])

    @property
    def complete(self) -> bool:
        return len(self) >= self.size

    def __getitem__(self, index) -> TensorDictBase:
        if isinstance(index, int) and not (-len(self) <= index < len(self)):
            raise IndexError(f"transition {index} out of range for a dataset of {len(self)}")
        return self.storage[index]

    def status_counts(self) -> dict[str, int]:
        if not len(self):
            return {}
        statuses = self.storage[: len(self)]["next", "fold_status"].reshape(-1)
        return {FoldStatus(int(v)).name: int((statuses == v).sum()) for v in statuses.unique()}

    # ------------------------------------------------------------------ writing
    def begin_session(self, **info) -> None:
        self._require_writable()
        self.metadata["sessions"].append(
            {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "transitions_before": len(self), "versions": software_versions(), **info}
        )
        self._write_metadata()

    def append(self, transitions: TensorDictBase) -> None:
        """Append a batch of transitions (``[N]``) and commit them to disk."""
        self._require_writable()
        if transitions.batch_dims != 1:
            raise ValueError(f"append expects a batch [N] of transitions, got batch size {transitions.batch_size}")
        room = self.size - len(self)
        if room <= 0:
            raise ValueError(f"the dataset at {self.path} is full ({self.size} transitions)")
        record = transitions[:room].select(*RECORD_KEYS, strict=True).cpu()
        record["checksum"] = transition_checksums(record)
        self.replay_buffer.extend(record)
        self.storage.dumps(self.path / "storage")  # commits the new length atomically
        counters = self.metadata["counters"]
        for status in record["next", "fold_status"].reshape(-1).tolist():
            name = FoldStatus(int(status)).name
            counters[name] = counters.get(name, 0) + 1
        if len(self) == self.size or len(self) % 25 == 0:
            self._write_metadata()

    def end_session(self, **info) -> None:
        self._require_writable()
        self.metadata["counters"] = self.status_counts()  # exact, recomputed from the data
        if self.metadata["sessions"]:
            self.metadata["sessions"][-1].update(
                ended=time.strftime("%Y-%m-%dT%H:%M:%S%z"), transitions_after=len(self), **info
            )
        self._write_metadata()

    def _require_writable(self) -> None:
        if not self.writable:
            raise ValueError(f"the dataset at {self.path} is open read-only")

    def _write_metadata(self) -> None:
        self.metadata["transitions"] = len(self)
        _atomic_write_json(self.path / "metadata.json", self.metadata)

    # ------------------------------------------------------------------ reading
    def damaged_transitions(self) -> list[int]:
        """Indices of the committed transitions whose data no longer match their checksum."""
        if not len(self):
            return []
        records = self.storage[: len(self)]
        differ = transition_checksums(records).reshape(-1) != records["checksum"].reshape(-1)
        return torch.nonzero(differ).reshape(-1).tolist()

    def usable(self) -> torch.Tensor:
        """Indices of the transitions to learn from: all but those whose fold the backend flagged as a
        simulator or robot failure (their next observation is the recovery state, not the fold's)."""
        statuses = self.storage[: len(self)]["next", "fold_status"].reshape(-1)
        bad = torch.zeros_like(statuses, dtype=torch.bool)
        for status in UNUSABLE_STATUSES:
            bad |= statuses == int(status)
        bad[self.skipped] = True
        return torch.nonzero(~bad).reshape(-1)

    def later_folds(self) -> torch.Tensor:
        """Per transition, how many of the transitions after it continue its episode: each starts from
        the observation the one before it reached (pixel-identical, one more fold since the reset)
        and is a usable fold, so its next observation is one the recorded folds reach. A soft reset,
        a flagged fold and the end of one of several datasets read as one end an episode."""
        n = len(self)
        if n < 2:
            return torch.zeros(n, dtype=torch.int64)
        records = self.storage[:n]
        if not torch.equal(records["index"].reshape(-1), torch.arange(n)):
            raise ValueError(f"the records of {self.path} do not carry their positions in their index field")
        ok = torch.zeros(n, dtype=torch.bool)
        ok[self.usable()] = True
        folds = records["fold_count"].reshape(-1)
        continues = ((records["pixels"][1:] == records["next", "pixels"][:-1]).flatten(1).all(1)
                     & (folds[1:] == folds[:-1] + 1) & ok[1:])
        later = torch.zeros(n, dtype=torch.int64)
        for t in range(n - 2, -1, -1):
            if continues[t]:
                later[t] = later[t + 1] + 1
        return later

    def coverage(self) -> torch.Tensor:
        """Per transition, the share of the flat towel's area that its observation shows: fabric
        pixels over the flat towel's (towel size over pixel size, squared), capped at 1."""
        env = self.metadata["settings"]["env"]
        flat_pixels = (float(env["towel_size"]) * int(env["resolution"]) / float(env["workspace_size"])) ** 2
        masks = self.storage[: len(self)]["fabric_mask"]
        return (masks.flatten(1).sum(1).double() / flat_pixels).clamp(max=1.0)

    def sampler_buffer(self, batch_size: int, transform=None, *, coverage_power: float = 0.0,
                       generator: torch.Generator | None = None) -> TensorDictReplayBuffer:
        """A replay buffer sampling from this dataset's usable transitions (read only): the on-disk
        storage itself, or an in-memory copy of the usable ones where some are flagged. Uniformly by
        default; with ``coverage_power`` p > 0 each transition in proportion to its observation's
        :meth:`coverage` to the power p (floored at 1%, so that every one can be drawn), by
        TorchRL's ``PrioritizedSampler`` with fixed priorities drawing from ``generator``."""
        check_coverage_power(coverage_power)
        keep = self.usable()
        if len(keep) == 0:
            raise ValueError(f"{self.path} has no usable transitions (fold statuses: {self.status_counts()})")
        if len(keep) == len(self):
            storage = self.storage
        else:
            storage = LazyTensorStorage(len(keep))
            storage.set(torch.arange(len(keep)), self.storage[keep])
        if coverage_power == 0:
            rb = TensorDictReplayBuffer(storage=storage, batch_size=batch_size)
        else:
            # beta 0: no importance weights; the sampled distribution itself is the point
            sampler = PrioritizedSampler(len(keep), alpha=1.0, beta=0.0)
            rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size, generator=generator)
            weights = self.coverage()[keep].clamp(min=0.01) ** coverage_power
            sampler.update_priority(torch.arange(len(keep)), weights.float())
        if transform is not None:
            rb.append_transform(transform)
        return rb
