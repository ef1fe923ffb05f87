"""DAgger's aggregate: one training dataset made of several, without copying a single image.

The aggregate is an ordinary edge-collect dataset folder whose ``images/`` are hard links to the parts'
images (a copy where the file system refuses a link). Episode numbers are renumbered so that every part's
episodes stay distinct (``--split route`` holds out whole episodes), and a ``part`` column says which
dataset each frame came from.
"""
from __future__ import annotations

import csv
import os
import shutil
from pathlib import Path

from edgebc.runtime.atomic import atomic_write_json, atomic_write_text, staged_dir
from edgebc.runtime.dataset import FORMAT, FORMAT_VERSION, read_labels, read_meta
from edgebc.runtime.errors import DatasetError


def aggregate(parts: list[str | os.PathLike], out: str | os.PathLike, *, extra_meta: dict | None = None) -> dict:
    """Write ``out``: every frame of every dataset in ``parts``, in order; returns its meta."""
    parts = [Path(p) for p in parts]
    if not parts:
        raise DatasetError("nothing to aggregate: no datasets given")
    specs, header, rows, localizers = [], None, [], []
    episodes_before = 0
    counts: dict[str, int] = {}
    with staged_dir(out) as tmp:
        (tmp / "images").mkdir()
        for k, part in enumerate(parts):
            csv_path, files, actions, ctx = read_labels(part)
            meta = read_meta(part)
            specs.append(meta.get("image_spec"))
            localizers.append((meta.get("perturbations") or {}).get("localizer"))
            with open(csv_path, newline="") as f:
                reader = csv.reader(f)
                part_header = next(reader)
                part_rows = list(reader)
            if header is None:
                header = list(part_header)
            for c in part_header:
                if c not in header:
                    header.append(c)
            ep_col = part_header.index("episode") if "episode" in part_header else None
            part_episodes = 0
            for i, row in enumerate(part_rows):
                rec = dict(zip(part_header, row))
                name = f"images/{len(rows):06d}.png"
                _link(csv_path.parent / rec["file"], tmp / name)
                rec["file"] = name
                if ep_col is not None and rec["episode"] != "":
                    part_episodes = max(part_episodes, int(rec["episode"]) + 1)
                    rec["episode"] = str(episodes_before + int(rec["episode"]))
                else:
                    rec["episode"] = f"p{k}-f{i}"
                rec["part"] = str(k)
                rows.append(rec)
            episodes_before += part_episodes
            for a, n in (meta.get("class_counts") or {}).items():
                counts[a] = counts.get(a, 0) + int(n)
        known = [s for s in specs if s is not None]
        if any(s != known[0] for s in known):
            raise DatasetError(f"cannot aggregate datasets of different image specs: {known}")
        columns = header if "part" in header else [*header, "part"]
        text = _csv([[r.get(c, "") for c in columns] for r in rows], columns)
        atomic_write_text(tmp / "labels.csv", text)
        meta = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "source": "edge-dagger aggregate",
            "image_spec": known[0] if known else None,
            "parts": [{"dataset": str(p.resolve()), "part": k} for k, p in enumerate(parts)],
            # the map matcher that drew the images, when every part was drawn under the same one (a bundle
            # trained on them ships it: bc.train's _localizer)
            **({"perturbations": {"localizer": localizers[0]}}
               if localizers[0] is not None and all(x == localizers[0] for x in localizers) else {}),
            **(extra_meta or {}),
            "frames": len(rows),
            "class_counts": counts,
        }
        atomic_write_json(tmp / "meta.json", meta)
    return meta


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # another file system, or one without hard links
        shutil.copy2(src, dst)


def _csv(rows: list[list[str]], columns: list[str]) -> str:
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    w.writerows(rows)
    return buf.getvalue()
