"""The label table of generated scenes, written as `scannetv2-labels.combined.tsv`.

Ids, raw categories and NYU40 classes follow ScanNet's table for these categories; readers
must still map ids through the tsv, as they do for real scans.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LabelRow:
    id: int
    raw_category: str
    category: str
    nyu40id: int
    nyu40class: str


LABELS: tuple[LabelRow, ...] = (
    LabelRow(1, "wall", "wall", 1, "wall"),
    LabelRow(2, "chair", "chair", 5, "chair"),
    LabelRow(3, "floor", "floor", 2, "floor"),
    LabelRow(4, "table", "table", 7, "table"),
    LabelRow(6, "sofa", "sofa", 6, "sofa"),
    LabelRow(7, "cabinet", "cabinet", 3, "cabinet"),
    LabelRow(9, "desk", "desk", 14, "desk"),
    LabelRow(17, "bookshelf", "bookshelf", 10, "bookshelf"),
    LabelRow(21, "armchair", "armchair", 5, "chair"),
    LabelRow(25, "lamp", "lamp", 35, "lamp"),
    LabelRow(41, "ceiling", "ceiling", 22, "ceiling"),
    LabelRow(88, "ottoman", "ottoman", 39, "otherfurniture"),
)

LABEL_ID: dict[str, int] = {row.raw_category: row.id for row in LABELS}

TSV_COLUMNS = ("id", "raw_category", "category", "count", "nyu40id", "nyuClass", "nyu40class")


def labels_tsv() -> str:
    """The tsv text: tab separated, one header line, one row per label."""
    lines = ["\t".join(TSV_COLUMNS)]
    for row in LABELS:
        lines.append("\t".join(str(v) for v in (row.id, row.raw_category, row.category, 1, row.nyu40id,
                                                 row.nyu40class, row.nyu40class)))
    return "\n".join(lines) + "\n"
