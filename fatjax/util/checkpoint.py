"""Checkpoint files that cannot execute code: arrays in an .npz (read with allow_pickle=False),
everything else as JSON, one file, a content hash, written atomically.

A checkpoint is a file users copy between machines and share, so reading one must never run
code planted in it: a SHA-256 proves the bytes are intact, not who wrote them. pickle is
therefore not used at all. The file is

    MAGIC line, the SHA-256 (hex) of the body, "\\n", body

where body is an uncompressed .npz holding the arrays `a0, a1, ...` and `__tree__`, the JSON
text (as uint8) of the payload with every array replaced by a reference to its entry. Only
numeric and boolean arrays are accepted on read (np.load refuses object arrays without
pickle), and the JSON is decoded with plain json.loads, so nothing in the file is ever called.

Storable payloads: dicts with string keys, lists, tuples, str, int, float (NaN and inf
included), bool, None, numpy arrays and scalars and anything np.asarray turns into a numeric
array (JAX arrays). Floats round-trip bit for bit (JSON holds Python's shortest repr; arrays
are stored raw), so a resumed run can equal an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fatjax.util.schema import ConfigError

__all__ = ["CheckpointError", "decode", "encode", "read_tree", "write_tree"]

_NUMERIC_KINDS = frozenset("biufc")


class CheckpointError(ConfigError):
    """An unreadable, corrupt, foreign or unsafe checkpoint; str(err) is one line naming the file."""


def _encode(obj: Any, arrays: list[np.ndarray], where: str) -> Any:
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, float)) and not isinstance(obj, np.generic):
        return obj if not isinstance(obj, float) else {"t": "float", "v": obj.hex()}
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise TypeError(f"{where}: checkpoint dict keys must be strings")
        return {"t": "dict", "v": {k: _encode(v, arrays, f"{where}.{k}") for k, v in obj.items()}}
    if isinstance(obj, (list, tuple)):
        items = [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(obj)]
        return {"t": "tuple" if isinstance(obj, tuple) else "list", "v": items}
    scalar = isinstance(obj, np.generic)
    arr = np.asarray(obj)
    if arr.dtype.kind not in _NUMERIC_KINDS:
        raise TypeError(f"{where}: a {type(obj).__name__} of dtype {arr.dtype} cannot be stored in a checkpoint")
    arrays.append(np.ascontiguousarray(arr))
    return {"t": "scalar" if scalar else "array", "v": f"a{len(arrays) - 1}"}


def encode(payload: Any) -> bytes:
    """The .npz body for `payload` (see the module docstring for what may be stored)."""
    arrays: list[np.ndarray] = []
    tree = _encode(payload, arrays, "payload")
    text = json.dumps(tree, allow_nan=False, separators=(",", ":")).encode()
    buf = io.BytesIO()
    np.savez(buf, __tree__=np.frombuffer(text, dtype=np.uint8), **{f"a{i}": a for i, a in enumerate(arrays)})
    return buf.getvalue()


def _decode(node: Any, arrays: dict[str, np.ndarray]) -> Any:
    if node is None or isinstance(node, (bool, str, int)):
        return node
    if isinstance(node, list):  # never written by encode: lists are tagged
        raise ValueError("untagged list")
    if not isinstance(node, dict) or set(node) != {"t", "v"}:
        raise ValueError("malformed tree node")
    t, v = node["t"], node["v"]
    if t == "float" and isinstance(v, str):
        return float.fromhex(v)
    if t == "dict" and isinstance(v, dict):
        return {k: _decode(x, arrays) for k, x in v.items()}
    if t in ("list", "tuple") and isinstance(v, list):
        items = [_decode(x, arrays) for x in v]
        return tuple(items) if t == "tuple" else items
    if t in ("array", "scalar") and isinstance(v, str) and v in arrays:
        return arrays[v][()] if t == "scalar" else arrays[v]
    raise ValueError(f"unknown tree node {t!r}")


def decode(body: bytes) -> Any:
    """Inverse of encode. ValueError (or another non-executing error) on anything malformed."""
    with np.load(io.BytesIO(body), allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}  # an object array raises here: pickle is off
    tree = arrays.pop("__tree__", None)
    if tree is None or tree.dtype != np.uint8 or tree.ndim != 1:
        raise ValueError("no payload tree")
    for name, a in arrays.items():
        if a.dtype.kind not in _NUMERIC_KINDS:
            raise ValueError(f"array {name} has dtype {a.dtype}")
    return _decode(json.loads(tree.tobytes().decode("utf-8")), arrays)


def write_tree(path: str | os.PathLike[str], payload: Any, magic: bytes) -> Path:
    """Write `payload` to `path` atomically: magic, the body's SHA-256, the body (encode)."""
    from fatjax.util.io import atomic_write_bytes

    body = encode(payload)
    digest = hashlib.sha256(body).hexdigest().encode()
    return atomic_write_bytes(path, magic + digest + b"\n" + body)


def read_tree(path: str | os.PathLike[str], magic: bytes, refused: dict[bytes, str] | None = None) -> Any:
    """The payload of the checkpoint `path`, its magic and hash checked. `refused` maps the magic
    lines of older formats (pickled ones) to the reason given for refusing them, unread.
    CheckpointError (one line naming the file) on any problem; nothing in the file is executed."""
    path = Path(path)

    def bad(why: str) -> CheckpointError:
        return CheckpointError(f"{path}: corrupt or truncated checkpoint ({why}); delete it, or run without --resume")

    try:
        data = path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"{path}: cannot read the checkpoint ({err.strerror or err})") from None
    for old, why in (refused or {}).items():
        if data.startswith(old):
            raise CheckpointError(f"{path}: {why}")
    if not data.startswith(magic):
        raise bad("not a checkpoint of this format")
    digest, sep, body = data[len(magic):].partition(b"\n")
    if not sep or len(digest) != 64:
        raise bad("no content hash")
    if hashlib.sha256(body).hexdigest().encode() != digest:
        raise bad("content hash mismatch")
    try:
        return decode(body)
    except Exception as err:  # malformed zip, object array, bad JSON: all refused, none executed
        raise bad(f"unreadable body: {type(err).__name__}") from None
