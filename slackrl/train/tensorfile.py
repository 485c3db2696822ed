"""Files of tensors and plain values: written atomically, read without ever running code from the file.

Policies and checkpoints hold only tensors and plain Python values (str, int, float, bool, None, and lists, tuples
and dicts of them); numpy's bit-generator states are dicts of ints. That is exactly what ``torch.load`` with
``weights_only=True`` rebuilds, and all it rebuilds: a file that asks the unpickler for anything else (a numpy
array, a class, ``os.system``) is refused with a one-line message, and nothing in it runs. Saving checks the same
rule, so a file slackrl writes always loads.
"""

from __future__ import annotations

import io
import pickle
import re
from pathlib import Path
from typing import Any

import torch

from slackrl.errors import SlackrlError
from slackrl.files.atomic import write_atomic

PLAIN_TYPES = (str, int, float, bool, type(None))
_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")
_TORCH_BOILERPLATE = ("Weights only load failed", "Please file an issue", "Check the documentation")


def check_plain(obj: Any, where: str = "value") -> None:
    """TypeError naming the first part of ``obj`` that is not a tensor or a plain value (exact types: a numpy
    float is a ``float`` subclass, but it pickles as a numpy object)."""
    if torch.is_tensor(obj) or type(obj) in PLAIN_TYPES:
        return
    if isinstance(obj, dict):
        for key, value in obj.items():
            if type(key) not in (str, int):
                raise TypeError(f"{where}: key {key!r} is a {type(key).__name__}, not a str or int")
            check_plain(value, f"{where}[{key!r}]")
        return
    if type(obj) in (list, tuple):
        for i, value in enumerate(obj):
            check_plain(value, f"{where}[{i}]")
        return
    raise TypeError(f"{where} is a {type(obj).__module__}.{type(obj).__name__}: only tensors and plain values are saved")


def tensor_bytes(obj: Any) -> bytes:
    """What :func:`save_tensors` writes, as bytes in memory (a policy travelling inside its record)."""
    check_plain(obj)
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def save_tensors(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, then rename over ``path``."""
    check_plain(obj)
    write_atomic(path, lambda fh: torch.save(obj, fh))


def load_tensors(path: str | Path, what: str, map_location: str | torch.device = "cpu") -> Any:
    """Read a file written by :func:`save_tensors`; SlackrlError naming ``what`` and the file when it is missing,
    unreadable, or holds anything but tensors and plain values."""
    path = Path(path)
    if not path.is_file():
        raise SlackrlError(f"{what} {path} is missing")
    with open(path, "rb") as fh:
        return _safe_load(fh, f"{what} {path}", map_location)


def load_tensor_bytes(data: bytes, label: str, map_location: str | torch.device = "cpu") -> Any:
    """:func:`load_tensors` for bytes in memory (a member of an archive); ``label`` names it in errors."""
    return _safe_load(io.BytesIO(data), label, map_location)


def _safe_load(fh: Any, label: str, map_location: str | torch.device) -> Any:
    try:
        return torch.load(fh, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if found := _GLOBAL.search(str(exc)):
            raise SlackrlError(
                f"{label} was not loaded: it holds a pickled Python object ({found.group(1).rstrip('.')}), and slackrl"
                " loads only tensors and plain values (see SECURITY.md)"
            ) from None
        raise SlackrlError(f"{label} is corrupt or unreadable: {_reason(exc)}") from None
    except Exception as exc:  # truncated archive, not a torch file at all, a tensor for an absent device
        raise SlackrlError(f"{label} is corrupt or unreadable: {_reason(exc)}") from None


def _reason(exc: BaseException) -> str:
    """The informative first line of an exception (torch's weights-only messages open with advice, not the cause)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    lines = [line for line in lines if not line.startswith(_TORCH_BOILERPLATE)] or [""]
    text = lines[0].split(". ")[0]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
