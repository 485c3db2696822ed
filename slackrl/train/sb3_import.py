"""Reading a Stable-Baselines3 model file without unpickling anything in it.

An SB3 ``.zip`` holds ``data`` (JSON; the values JSON cannot spell, such as the spaces and the policy class, are
cloudpickled under ``":serialized:"`` keys, next to plain copies of their attributes), ``policy.pth`` (the policy's
state dict), ``pytorch_variables.pth`` (SAC: ``log_ent_coef``) and the optimisers' states. This reads the two
``.pth`` members with the weights-only loader, the JSON as JSON, and drops every ``":serialized:"`` blob unread;
the spaces' shapes and bounds come from their plain attributes. Nothing is extracted to disk.
"""

from __future__ import annotations

import json
import math
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from slackrl.errors import SlackrlError
from slackrl.train.tensorfile import load_tensor_bytes

MAX_MEMBER_BYTES = 2**31
"""Largest archive member read (uncompressed): SB3 policies are megabytes; this stops a crafted archive that
would inflate to fill the memory."""

_CLASS_NAME = re.compile(r"<class '(?:[\w.]+\.)?(\w+)'>")
_FLOAT_DTYPES = ("float16", "float32", "float64")


@dataclass(frozen=True)
class Sb3Space:
    """A space as the JSON spells it: its class name ('Box', 'Discrete', ...), shape and dtype; a Box's bounds
    when the JSON lists every entry (numpy abbreviates arrays of over 1000 entries); a Discrete's ``n``."""

    kind: str
    shape: tuple[int, ...]
    dtype: str | None
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    n: int | None = None


@dataclass(frozen=True)
class Sb3Model:
    """What an SB3 model file holds, read safely."""

    path: Path
    policy: dict[str, torch.Tensor]
    """``policy.pth``: e.g. ``actor.latent_pi.0.weight``, ``actor.mu.weight``, ``critic.qf0.0.weight`` for SAC."""
    variables: dict[str, torch.Tensor]
    """``pytorch_variables.pth`` (SAC: ``log_ent_coef``); empty when absent."""
    data: dict[str, Any]
    """The JSON ``data`` with every ``":serialized:"`` blob removed (hyperparameters such as ``gamma``)."""
    observation_space: Sb3Space | None
    action_space: Sb3Space | None
    sb3_version: str | None

    @property
    def actor_hidden(self) -> tuple[int, ...]:
        """Hidden widths of the actor's MLP (``actor.latent_pi.{i}.weight`` rows, in layer order)."""
        layers = sorted((int(m.group(1)), v.shape[0]) for k, v in self.policy.items()
                        if (m := re.fullmatch(r"actor\.latent_pi\.(\d+)\.weight", k)))
        return tuple(width for _, width in layers)


def read_sb3_model(path: str | Path) -> Sb3Model:
    """Read an SB3 ``.zip``: weights with ``weights_only=True``, the rest from the JSON; SlackrlError naming the
    file for anything missing, malformed, oversized or asking to be unpickled."""
    path = Path(path)
    label = f"SB3 model {path}"
    if not path.is_file():
        raise SlackrlError(f"{label} is missing")
    try:
        with zipfile.ZipFile(path) as archive:
            members = {info.filename: info for info in archive.infolist()}
            if "policy.pth" not in members:
                raise SlackrlError(f"{label} has no policy.pth (is it a Stable-Baselines3 model?)")
            read = lambda name: _read_member(archive, members[name], label)  # noqa: E731
            policy = _state_dict(load_tensor_bytes(read("policy.pth"), f"policy.pth of {label}"), "policy.pth", label)
            variables = {}
            if "pytorch_variables.pth" in members:
                variables = _state_dict(load_tensor_bytes(read("pytorch_variables.pth"), f"pytorch_variables.pth of {label}"),
                                        "pytorch_variables.pth", label)
            data = _json_data(read("data"), label) if "data" in members else {}
            version = None
            if "_stable_baselines3_version" in members:
                version = read("_stable_baselines3_version").decode("utf-8", "replace").strip() or None
    except zipfile.BadZipFile as exc:
        raise SlackrlError(f"{label} is not a zip archive: {exc}") from None
    return Sb3Model(path, policy, variables, data, _space(data.get("observation_space")),
                    _space(data.get("action_space")), version)


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, label: str) -> bytes:
    if info.file_size > MAX_MEMBER_BYTES:
        raise SlackrlError(f"{label}: member {info.filename} would inflate to {info.file_size} bytes;"
                           f" refusing more than {MAX_MEMBER_BYTES}")
    with archive.open(info) as fh:
        data = fh.read(MAX_MEMBER_BYTES + 1)  # the header's size may lie
    if len(data) > MAX_MEMBER_BYTES:
        raise SlackrlError(f"{label}: member {info.filename} is larger than {MAX_MEMBER_BYTES} bytes")
    return data


def _state_dict(obj: Any, name: str, label: str) -> dict[str, torch.Tensor]:
    if not isinstance(obj, dict) or not all(isinstance(k, str) and torch.is_tensor(v) for k, v in obj.items()):
        raise SlackrlError(f"{name} of {label} is not a state dict (names → tensors)")
    return dict(obj)


def _json_data(raw: bytes, label: str) -> dict[str, Any]:
    try:
        data = json.loads(raw)
        if not isinstance(data, dict):
            raise SlackrlError(f"data of {label} is not a JSON object")
        return _without_serialized(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SlackrlError(f"data of {label} is not JSON: {exc}") from None
    except RecursionError:
        raise SlackrlError(f"data of {label} is nested too deeply to be a Stable-Baselines3 model's") from None


def _without_serialized(value: Any) -> Any:
    """The JSON with every ':serialized:' (cloudpickle, base64) entry dropped, at any depth."""
    if isinstance(value, dict):
        return {k: _without_serialized(v) for k, v in value.items() if k != ":serialized:"}
    if isinstance(value, list):
        return [_without_serialized(v) for v in value]
    return value


def _space(entry: Any) -> Sb3Space | None:
    """A space from the plain attributes SB3 writes beside its pickle (``_shape``, ``dtype``, ``low``, ``high``, ``n``)."""
    if not isinstance(entry, dict):
        return None
    match = _CLASS_NAME.search(str(entry.get(":type:", "")))
    shape_value = entry.get("_shape")
    if not match or not isinstance(shape_value, list) or not all(isinstance(d, int) and d >= 0 for d in shape_value):
        return None
    shape = tuple(shape_value)
    dtype = entry.get("dtype") if isinstance(entry.get("dtype"), str) else None
    return Sb3Space(match.group(1), shape, dtype, _array(entry.get("low"), shape, dtype),
                    _array(entry.get("high"), shape, dtype), _integer(entry.get("n")))


def _array(text: Any, shape: tuple[int, ...], dtype: str | None) -> np.ndarray | None:
    """An array from numpy's printed form ('[-1. -1. -8.]', nested brackets for more axes); None when abbreviated
    ('...') or not of ``shape``."""
    if not isinstance(text, str) or "..." in text:
        return None
    try:
        values = [float(token) for token in text.replace("[", " ").replace("]", " ").split()]
    except ValueError:
        return None
    if len(values) != math.prod(shape):
        return None
    return np.asarray(values, dtype=dtype if dtype in _FLOAT_DTYPES else np.float64).reshape(shape)


def _integer(value: Any) -> int | None:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lstrip("-").isdigit():
        return int(value)
    return None
