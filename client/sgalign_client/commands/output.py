"""How the client commands print: aligned tables for people, JSON (``--json``) for scripts."""

from __future__ import annotations

import base64
import json
import sys
from typing import Any, Iterable, Sequence, TextIO

from google.protobuf.message import Message


def message_to_dict(msg: Message) -> dict[str, Any]:
    """A protobuf message as plain JSON values: every field present (false and 0 included),
    64-bit integers as numbers (not proto3-JSON strings), bytes base64, field names as in the .proto."""
    out: dict[str, Any] = {}
    for fd in msg.DESCRIPTOR.fields:
        value = getattr(msg, fd.name)
        if fd.message_type is not None and fd.message_type.GetOptions().map_entry:
            out[fd.name] = {k: _value(v) for k, v in sorted(value.items())}
        elif fd.is_repeated:
            out[fd.name] = [_value(v) for v in value]
        elif fd.message_type is not None:
            out[fd.name] = message_to_dict(value) if msg.HasField(fd.name) else None
        elif fd.has_presence and not msg.HasField(fd.name):
            out[fd.name] = None
        else:
            out[fd.name] = _value(value)
    return out


def _value(v: Any) -> Any:
    if isinstance(v, Message):
        return message_to_dict(v)
    if isinstance(v, bytes):
        return base64.b64encode(v).decode()
    return v


def print_json(value: Any, out: TextIO | None = None) -> None:
    out = out or sys.stdout  # looked up per call: a default bound at import outlives a replaced stdout
    if isinstance(value, Message):
        value = message_to_dict(value)
    elif isinstance(value, list):
        value = [message_to_dict(v) if isinstance(v, Message) else v for v in value]
    json.dump(value, out, indent=2, sort_keys=False)
    out.write("\n")


def print_table(headers: Sequence[str], rows: Iterable[Sequence[Any]], out: TextIO | None = None) -> None:
    """Columns padded to their widest cell; floats with 3 decimals, booleans yes/no."""
    out = out or sys.stdout
    cells = [[_cell(v) for v in row] for row in rows]
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(headers)]
    out.write("  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip() + "\n")
    for r in cells:
        out.write("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() + "\n")
    if not cells:
        out.write("(none)\n")


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}"
    if v is None:
        return "-"
    return str(v)


def transform_cell(matrix: Sequence[float]) -> str:
    """A 4x4 row-major transform as 'yaw Y deg, t (x, y, z)'; '-' when absent."""
    if len(matrix) != 16:
        return "-"
    import math

    yaw = math.degrees(math.atan2(matrix[4], matrix[0]))
    return f"yaw {yaw:.1f} deg, t ({matrix[3]:.2f}, {matrix[7]:.2f}, {matrix[11]:.2f})"
