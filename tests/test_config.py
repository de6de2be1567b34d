"""The settings tree (`o2recon_core/config.py`): every setting by `--set section.key=value`, the
flat names of earlier versions refused naming the new key, and work folders they wrote refused
as stale rather than crashing."""

from __future__ import annotations

import dataclasses
import io
import typing
from pathlib import Path

import numpy as np
import pytest
import torch

from o2recon_core.cli import main
from o2recon_core.config import RENAMED, Config, config_from_dict, config_to_dict, make_config
from o2recon_core.errors import CheckpointError, ConfigError
from o2recon_core.fileio import write_bytes


def _leaves(cfg: object, prefix: str = "") -> list[tuple[str, object, object]]:
    """(dotted key, value, declared type) of every setting of the tree."""
    out = []
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        out += (_leaves(value, f"{prefix}{f.name}.") if dataclasses.is_dataclass(value)
                else [(prefix + f.name, value, hints[f.name])])
    return out


def _other(value: object, hint: object) -> str:
    """A command-line value unlike `value`, of the setting's type."""
    choices = [a for a in typing.get_args(hint) if typing.get_origin(hint) is typing.Literal]
    if choices:
        return next(c for c in choices if c != value)
    if isinstance(value, bool):
        return str(not value).lower()
    if isinstance(value, int):
        return str(value + 3)
    if isinstance(value, float):
        return repr(value + 0.125)
    if isinstance(value, tuple):
        return ",".join(str(v + 1) for v in value) or "2"
    return "elsewhere"


def test_every_setting_takes_set_section_key() -> None:
    leaves = _leaves(Config())
    for key, value, hint in leaves:
        changed = {k: v for k, v, _ in _leaves(make_config("extended", [f"{key}={_other(value, hint)}"]))}
        assert changed[key] != value, key
    keys = {key for key, _, _ in leaves}
    assert {"extract.resolution", "extract.keep_unseen", "fusion.voxel_m", "fusion.full_weight",
            "selection.min_frames", "inpaint.depth_samples", "priors.planes", "checkpoint_every"} <= keys
    assert not keys & set(RENAMED)
    cfg = make_config("fast", ["field.sdf.fine=grid", "extract.carve=false", "fusion.free_space_m=0.1"])
    assert config_from_dict(config_to_dict(cfg)) == cfg  # the JSON of checkpoints and run-scene's task files


@pytest.mark.parametrize("old", sorted(RENAMED))
def test_an_old_flat_name_names_the_new_key(old: str) -> None:
    with pytest.raises(ConfigError, match=rf"'{old}' is now '{RENAMED[old]}'"):
        make_config("fast", [f"{old}=1"])
    section, key = RENAMED[old].split(".")
    assert hasattr(getattr(Config(), section), key)


def test_the_cli_refuses_an_old_name_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["--progress", "quiet", "train", str(tmp_path), "--set", "extract_resolution=64"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'extract_resolution' is now 'extract.resolution'" in err[0]
    assert not any(tmp_path.iterdir())  # refused before anything is written


def test_a_checkpoint_of_the_flat_settings_is_stale_not_a_crash(tmp_path: Path) -> None:
    """A work folder trained before `extract` and `fusion` were sections: refused naming --force,
    for extraction and for a resume alike (its settings JSON has the flat names)."""
    from o2recon_core.train.checkpoint import checkpoint_path, load_field, resume_checkpoint

    old = config_to_dict(make_config("fast"))
    for section in ("extract", "fusion"):
        for key, value in old.pop(section).items():
            flat = next((k for k, v in RENAMED.items() if v == f"{section}.{key}"), None)
            if flat is not None:  # a setting added since had no flat name
                old[flat] = value
    state = {"iteration": 1, "field": {}, "optimizer": {}, "numpy_rng": {}, "torch_generator": torch.zeros(1),
             "config": old, "center": [0.0, 0.0, 0.0], "scale": 1.0,
             "views": {"frame_ids": [0], "digest": "x"}}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    path = checkpoint_path(tmp_path)
    write_bytes(path, buffer.getvalue())
    with pytest.raises(CheckpointError, match=r"stale.*extract_.*--force"):
        load_field(tmp_path)

    class Views:  # what the resume check reads before the settings
        center, scale, rotation = np.zeros(3), 1.0, np.eye(3)

    with pytest.raises(CheckpointError, match=r"stale.*--force"):
        resume_checkpoint(path, None, make_config("fast"), Views())  # type: ignore[arg-type]
