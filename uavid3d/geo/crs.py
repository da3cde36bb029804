"""Coordinate reference systems: parsing (with the spellings GCP files use), the one CRS
comparison, transformers, and the scene's world frame."""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..errors import InputError
from .datums import normalize_datum

__all__ = ["parse_crs", "same_crs", "transformer", "WorldFrame"]


def parse_crs(text: str, where: str):
    """A pyproj CRS from a GCP file line or a recipe entry. ODM also writes 'WGS84 UTM 32N'.
    Raises :class:`InputError` naming ``where``."""
    import pyproj

    s = text.strip()
    m = re.fullmatch(r"WGS84 UTM (\d{1,2})([NS])", s, flags=re.I)
    if m:
        s = f"EPSG:{32600 + int(m.group(1)) if m.group(2).upper() == 'N' else 32700 + int(m.group(1))}"
    try:
        return pyproj.CRS.from_user_input(s)
    except Exception:  # pyproj.exceptions.CRSError
        raise InputError(f"{where}: not a coordinate reference system pyproj knows: {text.strip()!r}") from None


def same_crs(a, b) -> bool:
    """Whether two CRSs (pyproj CRS or anything ``from_user_input`` takes) are the same
    horizontally: a LAS VLR often carries horizontal + vertical, so a compound CRS is compared
    by its horizontal part."""
    import pyproj

    a = a if isinstance(a, pyproj.CRS) else pyproj.CRS.from_user_input(a)
    b = b if isinstance(b, pyproj.CRS) else pyproj.CRS.from_user_input(b)
    if a.is_compound:
        a = a.sub_crs_list[0]
    if b.is_compound:
        b = b.sub_crs_list[0]
    return a.equals(b, ignore_axis_order=True)


def transformer(src, dst):
    """pyproj transformer, x/y = east/north (``always_xy``), from anything CRS-like."""
    from pyproj import CRS, Transformer

    return Transformer.from_crs(CRS.from_user_input(src), CRS.from_user_input(dst),
                                always_xy=True)  # fmt: skip


@dataclass
class WorldFrame:
    """The scene's world frame: projected CRS minus ``shift`` (x, y, z), heights in ``datum``."""

    crs: str
    shift: tuple[float, float, float]
    datum: str

    @classmethod
    def from_meta(cls, meta) -> WorldFrame:
        return cls(meta.crs, tuple(float(v) for v in meta.global_shift),
                   normalize_datum(meta.vertical_datum))  # fmt: skip
