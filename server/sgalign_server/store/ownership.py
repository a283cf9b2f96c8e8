"""Which map each stored fragment belongs to: the light lookup the access checks need."""

from __future__ import annotations

from typing import Iterable

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from sgalign_server.store.models import FragmentRow, MapRow


def fragment_maps(engine: Engine, fragment_ids: Iterable[int]) -> dict[int, str]:
    """Fragment id -> map name; ids not in the store are absent."""
    ids = sorted({int(i) for i in fragment_ids})
    if not ids:
        return {}
    q = (select(FragmentRow.id, MapRow.name).join(MapRow, FragmentRow.map_pk == MapRow.id)
         .where(FragmentRow.id.in_(ids)))
    with Session(engine) as s:
        return {int(f): m for f, m in s.execute(q)}
