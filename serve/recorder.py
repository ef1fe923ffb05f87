"""Append human demonstrations to a dataset folder in the edge-collect format, safe under concurrency and crashes.

The folder is the one ``edgebc.runtime.dataset`` defines (images/*.png, labels.csv, meta.json),
so ``edge-train RECORD_DIR`` trains on it directly. Guarantees:

- an image is written to a temp file, fsynced and renamed into place *before* its row exists,
  so a row never names a missing or partial image;
- a row is appended with one ``write`` + flush + fsync under a thread lock and an ``flock``
  (two servers on one folder are safe too), so rows never interleave or tear;
- labels.csv is created with its header atomically (write temp, then ``link``, which fails if
  another writer got there first); a torn last line left by a power cut is cut off on start-up;
- file names are generated here; nothing from a request becomes a path.
"""
from __future__ import annotations

import csv
import fcntl
import io
import os
import re
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.atomic import atomic_write_bytes, atomic_write_json
from edgebc.runtime.dataset import COLUMNS, FORMAT, FORMAT_VERSION, encode_png, format_row, read_meta
from edgebc.runtime.errors import DatasetError

#: What a client-chosen id may look like; anything else is refused, never "cleaned" into a path.
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
_ID = re.compile(ID_PATTERN)
HEADER = ",".join(COLUMNS) + "\n"


def valid_id(value: str | None) -> bool:
    return value is None or bool(_ID.match(value))


class DemoRecorder:
    """One dataset folder that many request threads append frames to."""

    def __init__(self, root: str | os.PathLike, meta: dict | None = None):
        self.root = Path(root)
        self.images = self.root / "images"
        self.labels = self.root / "labels.csv"
        self._lock = threading.Lock()
        try:
            self.images.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise DatasetError(f"cannot create record dir {self.root}: {e.strerror}") from None
        self._create_labels()
        self._repair_torn_tail()
        meta_path = self.root / "meta.json"
        spec = (meta or {}).get("image_spec")
        if meta_path.exists() and spec is not None:
            old = read_meta(self.root).get("image_spec") or spec
            if (old.get("height"), old.get("width")) != (spec.get("height"), spec.get("width")):
                raise DatasetError(
                    f"{meta_path}: recorded at {old.get('height')}x{old.get('width')}, this policy takes "
                    f"{spec.get('height')}x{spec.get('width')}; one dataset holds one image size, "
                    "use another --record-dir"
                )
        if not meta_path.exists():
            atomic_write_json(
                meta_path,
                {
                    "format": FORMAT,
                    "version": FORMAT_VERSION,
                    "source": "edge-serve /demonstrations",
                    "classes": list(ACTIONS),
                    **(meta or {}),
                    "note": "frames and class counts: count the rows of labels.csv",
                },
            )
        self.frames = self._count_rows()

    def _create_labels(self) -> None:
        if self.labels.exists():
            with open(self.labels, newline="") as f:
                first = f.readline()
            if first != HEADER:
                raise DatasetError(
                    f"{self.labels}: header is {first.strip()!r}, expected {HEADER.strip()!r}; "
                    "record into an empty folder or an edgebc dataset"
                )
            return
        fd, tmp = tempfile.mkstemp(prefix=".labels.", suffix=".tmp", dir=self.root)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(HEADER)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, self.labels)  # atomic create-if-absent: a concurrent creator wins, we keep theirs
            except FileExistsError:
                pass
        finally:
            os.unlink(tmp)

    def _repair_torn_tail(self) -> None:
        # A crash can only ever leave the *last* line partial (each row is one write); drop it.
        with open(self.labels, "rb+") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            data = f.read()
            if data and not data.endswith(b"\n"):
                f.truncate(data.rfind(b"\n") + 1)
                f.flush()
                os.fsync(f.fileno())

    def _count_rows(self) -> int:
        with open(self.labels, newline="") as f:
            return max(0, sum(1 for _ in csv.reader(f)) - 1)

    def add(
        self,
        image: np.ndarray,
        action_id: int,
        *,
        session_id: str | None = None,
        episode_id: str | None = None,
        step: int | None = None,
        t: float | None = None,
    ) -> str:
        """Store one frame and its label; returns the image's path relative to the record dir."""
        if not (valid_id(session_id) and valid_id(episode_id)):
            raise DatasetError(f"session/episode ids must match {ID_PATTERN}")
        # The episode column is what edge-train splits train/val by: one teleop session's episode each.
        episode = "-".join(p for p in (session_id, episode_id) if p) or "teleop"
        name = f"images/{time.time_ns() // 1_000_000:013d}-{uuid.uuid4().hex[:12]}.png"
        atomic_write_bytes(self.root / name, encode_png(image))
        ctx = {"episode": episode}
        if step is not None:
            ctx["step"] = int(step)
        if t is not None:
            ctx["t"] = float(t)
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(format_row(name, int(action_id), **ctx))
        line = buf.getvalue().encode("utf-8")
        with self._lock:
            fd = os.open(self.labels, os.O_WRONLY | os.O_APPEND)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                end = os.fstat(fd).st_size
                try:
                    if os.write(fd, line) != len(line):
                        raise OSError(f"short write to {self.labels} (disk full?)")
                    os.fsync(fd)
                except BaseException:
                    os.ftruncate(fd, end)  # undo: never leave a torn row for the next append to follow
                    raise
            finally:
                os.close(fd)  # closing releases the flock
            self.frames += 1
        return name
