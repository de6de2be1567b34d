"""Label names: ScanNet's `scannetv2-labels.combined.tsv` when present, else the NYU40 table.

The ids in `label-filt` images are the tsv's `id` column; the name shown is its `raw_category`
(what the annotator typed: "office chair", "kitchen cabinet"), which makes better prompts for
the in-painting and semantic stages than the coarse NYU40 class.
"""

from __future__ import annotations

import csv
from pathlib import Path

from o2recon_core.errors import ScanError

LABELS_TSV = "scannetv2-labels.combined.tsv"

NYU40_NAMES: dict[int, str] = dict(enumerate([
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror",
    "floor mat", "clothes", "ceiling", "books", "refridgerator", "television", "paper", "towel",
    "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink", "lamp",
    "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
], start=1))


def find_labels_tsv(folder: Path) -> Path | None:
    """The tsv in the scene folder or its parent (where ScanNet's download script puts it)."""
    for candidate in (folder / LABELS_TSV, folder.parent / LABELS_TSV):
        if candidate.is_file():
            return candidate
    return None


def read_labels_tsv(path: Path) -> dict[int, str]:
    """Map the tsv's `id` column to `raw_category`."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh, delimiter="\t")
            missing = {"id", "raw_category"} - set(reader.fieldnames or [])
            if missing:
                raise ScanError(path, f"missing column(s) {', '.join(sorted(missing))}; expected ScanNet's tab-separated label table")
            names: dict[int, str] = {}
            for line_no, row in enumerate(reader, start=2):
                try:
                    names[int(row["id"])] = row["raw_category"].strip()
                except (TypeError, ValueError):
                    raise ScanError(path, f"line {line_no}: id {row['id']!r} is not an integer") from None
            return names
    except OSError as exc:
        raise ScanError(path, f"unreadable ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ScanError(path, "not UTF-8 text") from None


def label_names_for(folder: Path) -> dict[int, str]:
    tsv = find_labels_tsv(folder)
    return read_labels_tsv(tsv) if tsv is not None else dict(NYU40_NAMES)
