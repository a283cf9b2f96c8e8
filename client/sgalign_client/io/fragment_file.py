"""The fragment file: the proto3 JSON form of ``sgalign.v1.Fragment`` (arrays base64-encoded).

It round-trips exactly: ``read_fragment(write_fragment(f))`` equals ``f`` bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from google.protobuf import json_format

from sgalign.v1 import fragment_pb2 as pb
from sgalign_client.convert import fragment_from_proto, fragment_to_proto
from sgalign_client.fragment import DEFAULT_LIMITS, NODE_BOUNDS, Fragment, Limits, ValidationError

#: For a file the CLI sends to a server: no size limits of its own, only the model's sanity bounds.
#: The server checks its configured limits (which may exceed the defaults) and answers
#: RESOURCE_EXHAUSTED naming the field.
SEND_LIMITS = dataclasses.replace(NODE_BOUNDS, max_nodes=1_000_000, max_edges=10_000_000)


def dumps_fragment(fragment: Fragment) -> str:
    return json_format.MessageToJson(fragment_to_proto(fragment), indent=1, sort_keys=True)


def loads_fragment(text: str, limits: Limits = DEFAULT_LIMITS) -> Fragment:
    try:
        msg = json_format.Parse(text, pb.Fragment())
    except json_format.ParseError as e:
        raise ValidationError("fragment file", str(e)) from None
    return fragment_from_proto(msg, limits)


def write_fragment(fragment: Fragment, path: str | os.PathLike) -> Path:
    """Write atomically (temp file + rename) so a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dumps_fragment(fragment))
    os.replace(tmp, path)
    return path


def read_fragment(path: str | os.PathLike, limits: Limits = DEFAULT_LIMITS) -> Fragment:
    return loads_fragment(Path(path).read_text(), limits)


def is_fragment_file(path: str | os.PathLike) -> bool:
    """True when ``path`` is JSON that looks like a fragment file (has ``nodes`` of objects with ``id``)."""
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError):
        return False
    nodes = data.get("nodes") if isinstance(data, dict) else None
    return isinstance(nodes, list) and all(isinstance(n, dict) and "id" in n for n in nodes[:5]) and "objects" not in data
