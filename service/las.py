"""A LAS/LAZ file's public header and (extended) variable-length records, read with struct and checked against the
file's own size before laspy reads anything: laspy trusts the header's counts, so a 3 KB file announcing
0xFFFFFFFF VLRs made it loop and allocate without end. Also the linear units the file's CRS declares.

Checked (ValueError naming the field otherwise): the header size is at least its version's and inside the file; the
offset to the point data lies between the header and the end of the file; the VLRs (54-byte headers plus their
payloads) fit between the header and the point data, walked one by one; the EVLRs (60-byte headers, LAS 1.4) start
at or after the point data and fit inside the file; the point format is 0..10 with a record length no shorter than
the format's; uncompressed, count x record length fits between the point data and the EVLRs (or the end); the
scales are finite and non-zero and the offsets finite. LAZ packs its points, so only the count limit bounds them.

Units: the CRS is read from the OGC WKT VLR (LASF_Projection 2112; preferred, as laspy prefers it) or the GeoTIFF
GeoKeyDirectory (LASF_Projection 34735: ProjLinearUnitsGeoKey 3076, VerticalUnitsGeoKey 4099). Metres, feet and
US survey feet (EPSG units 9001, 9002, 9003) are known; a unit this module does not know is refused rather than
taken as metres. An EPSG code alone (ProjectedCSTypeGeoKey without a units key) is resolved through the EPSG
database pyproj ships (a US state plane zone in US survey feet, say); a code it does not know is refused.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass

# The fields of the public header every version has (227 bytes), then those of 1.3 and 1.4 that matter here.
_HEADER = struct.Struct("<4sHH16sBB32s32sHHHIIBHI20s3d3d6d")
_WAVEFORM = struct.Struct("<Q")  # LAS 1.3+: at 227
_EXTENDED = struct.Struct("<QIQ")  # LAS 1.4+: at 235, start of the first EVLR, EVLR count, 64-bit point count
_VLR = struct.Struct("<H16sHH32s")  # 54 bytes
_EVLR = struct.Struct("<H16sHQ32s")  # 60 bytes
_HEADER_SIZES = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375, 5: 393}  # the smallest header of each minor version
_POINT_SIZES = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)  # record bytes of point formats 0..10
PROJECTION = "LASF_Projection"
WKT_RECORD, GEOKEYS_RECORD = 2112, 34735
PROJECTED_CS_TYPE, PROJ_LINEAR_UNITS, VERTICAL_UNITS = 3072, 3076, 4099
USER_DEFINED = 32767  # a GeoKey value: the CRS is described by other keys, not by an EPSG code
UNITS = {9001: ("metre", 1.0), 9002: ("foot", 0.3048), 9003: ("US survey foot", 1200 / 3937)}


@dataclass(frozen=True)
class LasHeader:
    """What the checks read: counts and offsets, the scales and the CRS's units as metres per unit."""

    version: tuple[int, int]
    compressed: bool
    point_count: int
    scales: tuple[float, float, float]
    horizontal_unit: tuple[str, float] = ("metre", 1.0)
    vertical_unit: tuple[str, float] = ("metre", 1.0)


def check_header(data: bytes) -> LasHeader:
    """The header of a LAS/LAZ file's bytes, every count and offset checked against len(data) (module docstring)."""
    size = len(data)
    if size < _HEADER.size:
        raise ValueError(f"the file has {size} bytes, fewer than the {_HEADER.size} of a LAS header")
    fields = _HEADER.unpack_from(data)
    major, minor = fields[4], fields[5]
    header_size, offset, vlr_count, format_id, record_length, legacy_count = fields[10:16]
    scales, offsets = fields[17:20], fields[20:23]
    smallest = _HEADER_SIZES.get(minor, _HEADER_SIZES[5])
    if not smallest <= header_size <= size:
        raise ValueError(f"header size {header_size} is not between the {smallest} bytes of a LAS {major}.{minor}"
                         f" header and the file's {size} bytes")
    if not header_size <= offset <= size:
        raise ValueError(f"the offset to the point data, {offset}, is not between the header's {header_size} bytes"
                         f" and the file's {size}")
    vlrs = _records(data, header_size, offset, vlr_count, _VLR, "VLR", "the point data")
    evlrs: list[tuple[str, int, bytes]] = []
    point_count, evlr_start = legacy_count, size
    if minor >= 4:
        evlr_start, evlr_count, point_count = _EXTENDED.unpack_from(data, 235)
        if evlr_count:
            if not offset <= evlr_start <= size:
                raise ValueError(f"the first EVLR starts at {evlr_start}, not between the point data (at {offset})"
                                 f" and the end of the file ({size} bytes)")
            evlrs = _records(data, evlr_start, size, evlr_count, _EVLR, "EVLR", "the end of the file")
        else:
            evlr_start = size
    compressed = bool(format_id & 0xC0)  # bit 7 (or 6): LAZ
    point_format = format_id & 0x3F
    if point_format >= len(_POINT_SIZES):
        raise ValueError(f"unknown point format {point_format}")
    if record_length < _POINT_SIZES[point_format]:
        raise ValueError(f"point record length {record_length} is shorter than the {_POINT_SIZES[point_format]}"
                         f" bytes of point format {point_format}")
    if not compressed and point_count * record_length > evlr_start - offset:
        raise ValueError(f"the header announces {point_count} points ({point_count * record_length} bytes) but the"
                         f" file has {evlr_start - offset} bytes of point data")
    for axis, scale, shift in zip("xyz", scales, offsets):
        if not math.isfinite(scale) or scale == 0:
            raise ValueError(f"the {axis} scale is {scale}; a scale must be a finite non-zero number")
        if not math.isfinite(shift):
            raise ValueError(f"the {axis} offset is {shift}; an offset must be a finite number")
    horizontal, vertical = _units(vlrs + evlrs)
    return LasHeader((major, minor), compressed, point_count, scales, horizontal, vertical)


def _records(data: bytes, start: int, end: int, count: int, layout: struct.Struct, what: str,
             limit: str) -> list[tuple[str, int, bytes]]:
    """(user id, record id, payload) of `count` records from `start`, each inside [start, end): walked one by one,
    never more than the bytes allow."""
    if count * layout.size > end - start:
        raise ValueError(f"the header announces {count} {what}s ({layout.size} bytes each at least), more than the"
                         f" {end - start} bytes between their start and {limit}")
    records, position = [], start
    for number in range(count):
        if position + layout.size > end:
            raise ValueError(f"{what} {number + 1} of {count} starts past {limit}")
        _, user, record_id, length, _ = layout.unpack_from(data, position)
        position += layout.size
        if position + length > end:
            raise ValueError(f"{what} {number + 1} of {count} announces {length} bytes, past {limit}")
        records.append((user.rstrip(b"\0").decode("ascii", "replace"), record_id, data[position:position + length]))
        position += length
    return records


# --- units of the CRS ------------------------------------------------------------------------------------------


Unit = tuple[str, float]


def _units(records: list[tuple[str, int, bytes]]) -> tuple[Unit, Unit]:
    """(horizontal, vertical) units as (name, metres per unit), metres where the file declares none."""
    wkt = next((payload for user, rid, payload in records if user == PROJECTION and rid == WKT_RECORD), None)
    if wkt is not None:
        return _wkt_units(wkt.rstrip(b"\0").decode("utf-8", "replace"))
    geokeys = next((payload for user, rid, payload in records if user == PROJECTION and rid == GEOKEYS_RECORD), None)
    if geokeys is not None:
        return _geokey_units(geokeys)
    return ("metre", 1.0), ("metre", 1.0)


def _geokey_units(payload: bytes) -> tuple[Unit, Unit]:
    """The units of ProjLinearUnitsGeoKey and VerticalUnitsGeoKey in a GeoKeyDirectory (uint16 entries)."""
    shorts = struct.unpack(f"<{len(payload) // 2}H", payload[: len(payload) // 2 * 2])
    keys = {}
    for i in range(4, min(4 + 4 * (shorts[3] if len(shorts) >= 4 else 0), len(shorts) - 3), 4):
        key, location, _, value = shorts[i:i + 4]
        if location == 0:  # the value is in the entry itself (units are always so)
            keys[key] = value
    if PROJ_LINEAR_UNITS in keys:
        horizontal = _epsg_unit(keys[PROJ_LINEAR_UNITS], "ProjLinearUnitsGeoKey")
    elif keys.get(PROJECTED_CS_TYPE, USER_DEFINED) != USER_DEFINED:
        horizontal = _projected_crs_unit(keys[PROJECTED_CS_TYPE])
    else:
        horizontal = UNITS[9001]
    vertical = _epsg_unit(keys[VERTICAL_UNITS], "VerticalUnitsGeoKey") if VERTICAL_UNITS in keys else horizontal
    return horizontal, vertical


def _projected_crs_unit(code: int) -> Unit:
    """The linear unit of the projected CRS EPSG:code, from the EPSG database of pyproj (imported only here)."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        crs = CRS.from_epsg(code)
    except CRSError:
        raise ValueError(f"the CRS is EPSG:{code} (ProjectedCSTypeGeoKey), which the EPSG database does not know;"
                         " declare its unit (ProjLinearUnitsGeoKey) or store the tile in metres") from None
    axis = crs.axis_info[0] if crs.is_projected and crs.axis_info else None
    if axis is None or not math.isfinite(axis.unit_conversion_factor) or axis.unit_conversion_factor <= 0:
        raise ValueError(f"the CRS EPSG:{code} ({crs.name}) given as ProjectedCSTypeGeoKey is not a projected CRS in"
                         " a length unit; store the tile in a projected CRS")
    return axis.unit_name, float(axis.unit_conversion_factor)


def _epsg_unit(code: int, key: str) -> Unit:
    if code not in UNITS:
        raise ValueError(f"the CRS's {key} is unit code {code}, which is not metre, foot or US survey foot;"
                         " store the tile in metres")
    return UNITS[code]


_TOKEN = re.compile(r'\s*(?:"((?:[^"]|"")*)"|([^\[\](),"]+)|([\[\](),]))')
# Subtrees whose units are not the CRS's axes: angles of the base CRS, a conversion's parameters, datums.
_SKIP = {"GEOGCS", "BASEGEOGCRS", "BASEGEODCRS", "GEODCRS", "CONVERSION", "PROJECTION", "PARAMETER", "DATUM",
         "VERT_DATUM", "VDATUM", "VERTICALDATUM", "TOWGS84", "PRIMEM", "SPHEROID", "ELLIPSOID"}


def _wkt_units(text: str) -> tuple[Unit, Unit]:
    """The linear units of a WKT (1 or 2) CRS: the projected CRS's and the vertical CRS's (the projected one's
    where there is none)."""
    tree = _parse_wkt(text)
    horizontal = _unit_of(_find(tree, ("PROJCS", "PROJCRS", "PROJECTEDCRS"))) or ("metre", 1.0)
    vertical = _unit_of(_find(tree, ("VERT_CS", "VERTCRS", "VERTICALCRS"))) or horizontal
    for name, factor in (horizontal, vertical):
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"the CRS's unit {name!r} has the factor {factor}")
    return horizontal, vertical


WktNode = tuple[str, list]


def _parse_wkt(text: str) -> WktNode:
    """WKT as nested (keyword, [values and nodes]); ValueError when it does not parse."""
    tokens = [m.group(1) if m.group(1) is not None else (m.group(2) or m.group(3)).strip()
              for m in _TOKEN.finditer(text)]
    root: WktNode = ("", [])
    stack = [root]
    for token in filter(None, tokens):
        if token in ("[", "("):
            values = stack[-1][1]
            if not values or not isinstance(values[-1], str):
                raise ValueError("the CRS's WKT does not parse")
            node: WktNode = (values.pop().upper(), [])
            values.append(node)
            stack.append(node)
        elif token in ("]", ")"):
            if len(stack) == 1:
                raise ValueError("the CRS's WKT does not parse")
            stack.pop()
        elif token != ",":
            stack[-1][1].append(token)
    return root


def _find(node: WktNode, names: tuple[str, ...]) -> WktNode | None:
    for child in node[1]:
        if isinstance(child, tuple):
            if child[0] in names:
                return child
            found = _find(child, names)
            if found is not None:
                return found
    return None


def _unit_of(node: WktNode | None) -> Unit | None:
    """The first UNIT or LENGTHUNIT of a CRS node outside the subtrees of _SKIP, as (name, metres per unit)."""
    if node is None:
        return None
    for child in node[1]:
        if isinstance(child, tuple) and child[0] in ("UNIT", "LENGTHUNIT") and len(child[1]) >= 2:
            try:
                return str(child[1][0]), float(child[1][1])
            except ValueError:
                raise ValueError(f"the CRS's unit {child[1][0]!r} has no numeric factor") from None
    for child in node[1]:
        if isinstance(child, tuple) and child[0] not in _SKIP:
            found = _unit_of(child)
            if found is not None:
                return found
    return None
