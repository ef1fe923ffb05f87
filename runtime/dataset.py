"""The behavior-cloning dataset format, defined once: written by edge-collect and /demonstrations, read by edge-train.

A dataset is a folder::

    images/000000.png ...     grayscale uint8 path images
    labels.csv                file,fwd,left,right,stop (one-hot, the reference format),
                              then episode,route,town_seed,step,t,x,y,yaw,speed, then any extra
                              columns a writer declared (edge-collect --driver: driver,policy_action)
    meta.json                 town parameters, image spec, seeds, class counts, version

A bare reference-format CSV (just ``file,fwd,left,right,stop``, paths relative to the CSV
or to an image folder) loads too.
"""
from __future__ import annotations

import csv
import hashlib
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import versioned
from .actions import ACTIONS, LABEL_COLUMNS, NUM_ACTIONS
from .atomic import atomic_write_json, atomic_write_text, staged_dir
from .errors import DatasetError
from .imagespec import ImageSpec
from .outputs import OutputKind

FORMAT = "edgebc.dataset"
FORMAT_VERSION = 1
#: How ``--out`` recognises an earlier dataset it may replace.
OUTPUT = OutputKind("dataset", "meta.json", FORMAT)
#: Per-frame context columns after the one-hot label.
CONTEXT_COLUMNS: tuple[str, ...] = ("episode", "route", "town_seed", "step", "t", "x", "y", "yaw", "speed")
COLUMNS: tuple[str, ...] = ("file", *LABEL_COLUMNS, *CONTEXT_COLUMNS)


def format_row(file: str, action_id: int, extra_columns: tuple[str, ...] = (), **context) -> list[str]:
    """One labels.csv row: the file, the one-hot label, then the context and extra columns (blank if absent)."""
    onehot = ["1" if i == action_id else "0" for i in range(NUM_ACTIONS)]
    ctx = []
    for c in (*CONTEXT_COLUMNS, *extra_columns):
        v = context.get(c, "")
        ctx.append(f"{v:.4f}" if isinstance(v, float) else str(v))
    return [file, *onehot, *ctx]


def rows_to_csv(rows: list[list[str]], header: bool = True, extra_columns: tuple[str, ...] = ()) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if header:
        w.writerow((*COLUMNS, *extra_columns))
    w.writerows(rows)
    return buf.getvalue()


def encode_png(image: np.ndarray) -> bytes:
    from .extras import require

    cv2 = require("cv2", "images")  # decoding image files is the only use of OpenCV in the runtime

    ok, buf = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - cv2 only fails on invalid arrays
        raise DatasetError("could not encode image as PNG")
    return buf.tobytes()


class DatasetWriter:
    """Write a dataset atomically: everything goes to a temp folder renamed into place on ``close()``.

    Use as a context manager; an exception inside the block leaves no partial dataset behind.
    ``extra_columns`` are per-frame columns written after the standard ones (``add(..., name=value)``).
    """

    def __init__(self, out_dir: str | os.PathLike, meta: dict | None = None, extra_columns: tuple[str, ...] = ()):
        clash = set(extra_columns) & set(COLUMNS)
        if clash:
            raise ValueError(f"extra columns {sorted(clash)} are standard columns already")
        self.out_dir = Path(out_dir)
        self.extra_columns = tuple(extra_columns)
        self.meta = dict(meta or {})
        self._stage = staged_dir(self.out_dir)
        self._tmp: Path | None = None
        self._rows: list[list[str]] = []
        self.counts = [0] * NUM_ACTIONS

    def __enter__(self) -> "DatasetWriter":
        self._tmp = self._stage.__enter__()
        (self._tmp / "images").mkdir()
        return self

    def add(self, image: np.ndarray, action_id: int, **context) -> str:
        """Add one frame; returns its file name relative to the dataset root."""
        assert self._tmp is not None, "use DatasetWriter as a context manager"
        name = f"images/{len(self._rows):06d}.png"
        (self._tmp / name).write_bytes(encode_png(image))
        self._rows.append(format_row(name, int(action_id), self.extra_columns, **context))
        self.counts[int(action_id)] += 1
        return name

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            assert self._tmp is not None
            atomic_write_text(self._tmp / "labels.csv", rows_to_csv(self._rows, extra_columns=self.extra_columns))
            meta = {"format": FORMAT, "version": FORMAT_VERSION, **self.meta,
                    "frames": len(self._rows), "class_counts": dict(zip(ACTIONS, self.counts))}
            atomic_write_json(self._tmp / "meta.json", meta)
        return bool(self._stage.__exit__(exc_type, exc, tb))


@dataclass
class Dataset:
    """A dataset decoded into memory: ``images`` N x H x W uint8, ``actions`` N int64."""

    root: Path
    files: list[str]
    images: np.ndarray
    actions: np.ndarray
    context: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def episodes(self) -> np.ndarray:
        """Episode id per frame; a bare reference CSV has none, so every frame is its own episode."""
        ep = self.context.get("episode")
        if ep is None or all(e == "" for e in ep):
            return np.array([f"frame{i}" for i in range(len(self))])
        return ep

    def class_counts(self) -> dict[str, int]:
        return dict(zip(ACTIONS, np.bincount(self.actions, minlength=NUM_ACTIONS).tolist()))

    def content_hash(self) -> str:
        """sha256 over the labels and pixels: identifies the training data in a checkpoint."""
        h = hashlib.sha256()
        h.update(self.actions.astype(np.int64).tobytes())
        h.update(np.ascontiguousarray(self.images).tobytes())
        return h.hexdigest()


META = "meta.json"
META_FIX = "repair or delete it (edge-collect writes it; a dataset loads without one)"


def read_meta(folder: str | os.PathLike) -> dict:
    """``folder/meta.json`` as a dict ({} when there is none); a corrupt or non-object file, another
    format, a newer version or a bad ``image_spec`` is one DatasetError line naming the file."""
    path = Path(folder) / META
    if not os.path.lexists(path):
        return {}
    meta = versioned.parse_object(
        versioned.read_bytes(path, error=DatasetError, fix=META_FIX), path, error=DatasetError, fix=META_FIX
    )
    if "format" in meta:  # written by edgebc; hand-made metas without one are accepted as they are
        versioned.check_format(
            meta, path, format=FORMAT, versions=range(1, FORMAT_VERSION + 1), error=DatasetError,
            fix="re-collect it with this edgebc", version_key="version",
        )
    if "image_spec" in meta:
        try:
            ImageSpec.from_dict(meta["image_spec"])
        except ValueError as e:
            raise DatasetError(f"{path}: {e}; {META_FIX}") from None
    return meta


def _resolve_csv(path: Path) -> Path:
    if path.is_dir():
        csv_path = path / "labels.csv"
        if not csv_path.exists():
            raise DatasetError(f"{path} is not a dataset: no labels.csv in it")
        return csv_path
    if not path.exists():
        raise DatasetError(f"dataset not found: {path}")
    return path


def read_labels(path: str | os.PathLike) -> tuple[Path, list[str], np.ndarray, dict[str, np.ndarray]]:
    """Parse labels.csv (or a reference CSV): (csv path, files, action ids, context columns)."""
    csv_path = _resolve_csv(Path(path))
    try:
        with open(csv_path, newline="") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            missing = [c for c in ("file", *LABEL_COLUMNS) if c not in header]
            if missing:
                need = ",".join(("file", *LABEL_COLUMNS))
                raise DatasetError(f"{csv_path}: missing column(s) {', '.join(missing)} (need {need})")
            files, actions = [], []
            # the standard context columns present, then any extra ones, kept as text
            ctx_cols = [c for c in CONTEXT_COLUMNS if c in header]
            ctx_cols += [c for c in header if c not in ctx_cols and c not in ("file", *LABEL_COLUMNS)]
            ctx: dict[str, list] = {c: [] for c in ctx_cols}
            for lineno, row in enumerate(reader, start=2):
                try:
                    onehot = [float(row[c]) for c in LABEL_COLUMNS]
                except (TypeError, ValueError):
                    raise DatasetError(
                        f"{csv_path}:{lineno}: label columns must be 0/1, got {[row.get(c) for c in LABEL_COLUMNS]}"
                    ) from None
                if sorted(onehot) != [0.0] * (NUM_ACTIONS - 1) + [1.0]:
                    raise DatasetError(
                        f"{csv_path}:{lineno}: label {onehot} is not one-hot over {','.join(LABEL_COLUMNS)}"
                    )
                files.append(row["file"])
                actions.append(int(np.argmax(onehot)))
                for c in ctx_cols:
                    ctx[c].append(row[c])
    except UnicodeDecodeError:
        raise DatasetError(f"{csv_path} is not a text CSV file") from None
    if not files:
        raise DatasetError(f"{csv_path} has no rows")
    return csv_path, files, np.asarray(actions, dtype=np.int64), {c: np.asarray(v) for c, v in ctx.items()}


def load_dataset(
    path: str | os.PathLike, images_dir: str | os.PathLike | None = None, *, progress: bool = True
) -> Dataset:
    """Load a dataset folder or reference CSV and decode every image once into memory.

    Images must all share one size and be grayscale (3-channel PNGs are converted).
    """
    from .extras import require

    cv2 = require("cv2", "images")

    from .cli import progress as bar

    csv_path, files, actions, ctx = read_labels(path)
    root = Path(images_dir) if images_dir is not None else csv_path.parent
    meta = read_meta(csv_path.parent)
    first = None
    images = None
    for i, name in enumerate(bar(files, desc="decode images", disable=None if progress else True)):
        p = root / name
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            if not p.exists():
                raise DatasetError(f"{csv_path}: image {name} (row {i + 2}) not found under {root}")
            raise DatasetError(f"{p}: not a readable image")
        if first is None:
            first = img.shape
            images = np.empty((len(files), *first), dtype=np.uint8)
        elif img.shape != first:
            raise DatasetError(f"{p}: size {img.shape} differs from the first image's {first}")
        images[i] = img
    return Dataset(root=root, files=files, images=images, actions=actions, context=ctx, meta=meta)
