"""Model configs as JSON: the `config.json` every checkpoint holds beside its weights.

In the spirit of `save_pretrained`: a checkpoint describes its own architecture, so loading it never
re-derives the model from a preset name (presets may change; a checkpoint must not). The file is the
config dataclass tree written field by field (enums as their values, tuples as lists) under a
`model_type` tag; reading it back is strict: an unknown or a missing field is an error naming the file
and the field's path, and every value goes through the dataclass's own validation. The reading is
`occvla.config_validation.parse_config` (pydantic), the same as a training YAML's.

The one exception to "missing is an error": a field added to the architecture after checkpoints were
written (`ADDED_FIELDS`), which a file without it reads as the value that reproduces the model it was
written for (the behaviour before the field existed), never as whatever the default is today.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from pathlib import Path
from typing import Any

from occvla.config_validation import parse_config
from occvla.models.config import OccVLAConfig
from occvla.models.vqvae_config import VQVAEConfig

MODEL_CONFIG_FILE = "config.json"
_TYPE_KEY = "model_type"
# The tag written in config.json -> the config class it holds.
_MODEL_TYPES: dict[str, type] = {"occvla": OccVLAConfig, "scene_vqvae": VQVAEConfig}


# model_type -> (path of a field inside the config tree, the value a file written before it existed
# means). Only fields whose absence has exactly one meaning belong here.
ADDED_FIELDS: dict[str, tuple[tuple[tuple[str, ...], Any], ...]] = {
    # Issue 24: before PlanningHeadConfig.use_visual every planning head read the pooled visual vector.
    "occvla": ((("planning", "use_visual"), True),),
}


class ModelConfigError(ValueError):
    """A model config file that cannot be read back into its config class (names file and field)."""


def _plain(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.value
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def config_to_dict(config: OccVLAConfig | VQVAEConfig) -> dict[str, Any]:
    tag = next(name for name, cls in _MODEL_TYPES.items() if isinstance(config, cls))
    return {_TYPE_KEY: tag, **_plain(config)}


def config_from_dict(data: dict[str, Any], where: str) -> OccVLAConfig | VQVAEConfig:
    if not isinstance(data, dict) or data.get(_TYPE_KEY) not in _MODEL_TYPES:
        found = data.get(_TYPE_KEY) if isinstance(data, dict) else data
        raise ModelConfigError(f"{where}: {_TYPE_KEY} must be one of {', '.join(_MODEL_TYPES)}, got {found!r}")
    fields = _with_added_fields(data[_TYPE_KEY], {k: v for k, v in data.items() if k != _TYPE_KEY})
    return parse_config(_MODEL_TYPES[data[_TYPE_KEY]], fields, where, ModelConfigError, every_field=True)


def _with_added_fields(model_type: str, fields: dict[str, Any]) -> dict[str, Any]:
    """`fields` with every `ADDED_FIELDS` entry it predates filled in (a copy; the input is not changed).
    A parent that is missing or not a mapping is left as it is, for the strict reading to name."""
    fields = dict(fields)
    for path, value in ADDED_FIELDS.get(model_type, ()):
        *parents, name = path
        node = fields
        for key in parents:
            if not isinstance(node.get(key), dict):
                break
            node[key] = dict(node[key])  # copy on the way down: the caller's tree stays as it was
            node = node[key]
        else:
            node.setdefault(name, value)
    return fields


def config_to_json(config: OccVLAConfig | VQVAEConfig) -> str:
    return json.dumps(config_to_dict(config), indent=1)


def read_model_config(path: Path) -> OccVLAConfig | VQVAEConfig:
    """A config.json (a checkpoint's, or one written by hand in the same form)."""
    path = Path(path)
    if not path.is_file():
        raise ModelConfigError(f"{path}: model config file does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ModelConfigError(f"{path}: not valid JSON ({exc})") from None
    return config_from_dict(data, str(path))


def read_occvla_config(path: Path) -> OccVLAConfig:
    config = read_model_config(path)
    if not isinstance(config, OccVLAConfig):
        raise ModelConfigError(f"{path}: holds a {type(config).__name__}, not an OccVLA model config")
    return config
