"""Tetrahedral meshes: `results/{specimen}/tet.vtu` (VTK XML UnstructuredGrid, ASCII).

    write_tet(path, points, tets, point_data=None, cell_data=None)
    read_tet(path) -> TetMesh(points (N, 3) float64 m, tets (E, 4) int64, point_data, cell_data)

Only linear tetrahedra (VTK cell type 10), positively oriented (det[x1-x0, x2-x0, x3-x0] > 0).
Floats are written with 17 significant digits, so a read gives back the same numbers and the
same content gives the same bytes. ParaView and pyvista open the file as it is.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_write_text
from .bundle_io import MAX_EXTENT_M, MIN_EXTENT_M, FormatError

VTK_TETRA = 10


class TetError(FormatError):
    """A tet mesh file that does not follow this format."""


@dataclass
class TetMesh:
    points: np.ndarray                        # (N, 3) m
    tets: np.ndarray                          # (E, 4) int64, positive volume
    point_data: dict = field(default_factory=dict)   # name -> (N,) or (N, k) float64
    cell_data: dict = field(default_factory=dict)    # name -> (E,) or (E, k) float64


def tet_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    x = points[tets]
    return np.linalg.det(np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)) / 6.0


def check_tet(points, tets, label, point_data=None, cell_data=None) -> TetMesh:
    """Validate a mesh (finite points in m, tets in range, distinct vertices, positive volume)."""
    def fail(fld, msg):
        raise TetError(label, fld, msg)
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4:
        fail("Points", f"shape {pts.shape}, expected (N, 3) with N >= 4")
    pts = pts.astype(np.float64)
    if not np.isfinite(pts).all():
        fail("Points", f"non-finite value at point {int(np.argwhere(~np.isfinite(pts))[0, 0])}")
    extent = float(np.ptp(pts, axis=0).max())
    if extent > MAX_EXTENT_M:
        fail("Points", f"extent {extent:g} m is above {MAX_EXTENT_M:g} m; looks like millimetres (lengths must be in m)")
    if extent < MIN_EXTENT_M:
        fail("Points", f"extent {extent:g} m is below 1 mm; looks like a unit error (lengths must be in m)")
    t = np.asarray(tets)
    if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0 or not np.issubdtype(t.dtype, np.integer):
        fail("Cells", f"shape {t.shape} dtype {t.dtype}, expected (E, 4) integers with E >= 1")
    t = t.astype(np.int64)
    if t.min() < 0 or t.max() >= len(pts):
        fail("Cells", f"point index {int(t.min() if t.min() < 0 else t.max())} out of range [0, {len(pts)})")
    s = np.sort(t, axis=1)
    dup = np.flatnonzero((s[:, 1:] == s[:, :-1]).any(axis=1))
    if dup.size:
        fail("Cells", f"tetrahedron {int(dup[0])} repeats a point: {t[dup[0]].tolist()}")
    vol = tet_volumes(pts, t)
    bad = np.flatnonzero(vol <= 0)
    if bad.size:
        fail("Cells", f"tetrahedron {int(bad[0])} has volume {vol[bad[0]]:.3g} m^3 (inverted or flat; "
                      "expected positive orientation)")
    out = {}
    for kind, data, n in (("PointData", point_data, len(pts)), ("CellData", cell_data, len(t))):
        d = {}
        for name, a in (data or {}).items():
            a = np.asarray(a, dtype=np.float64)
            if a.ndim not in (1, 2) or len(a) != n:
                fail(f"{kind}.{name}", f"shape {a.shape}, expected ({n},) or ({n}, k)")
            if not np.isfinite(a).all():
                fail(f"{kind}.{name}", "values must be finite")
            d[str(name)] = a
        out[kind] = d
    return TetMesh(pts, t, out["PointData"], out["CellData"])


def _fmt(a: np.ndarray, floats: bool) -> str:
    flat = a.reshape(len(a), -1)
    if floats:
        return "\n".join(" ".join(repr(float(v)) for v in row) for row in flat)
    return "\n".join(" ".join(str(int(v)) for v in row) for row in flat)


def _array(name, a, floats=True, vtype=None):
    comps = 1 if a.ndim == 1 else a.shape[1]
    vtype = vtype or ("Float64" if floats else "Int64")
    return (f'<DataArray type="{vtype}" Name="{name}" NumberOfComponents="{comps}" format="ascii">\n'
            f"{_fmt(a, floats)}\n</DataArray>")


def write_tet(path, points, tets, point_data=None, cell_data=None) -> None:
    """Validate, then write the mesh as VTK XML (ASCII) atomically."""
    m = check_tet(points, tets, path, point_data, cell_data)
    E = len(m.tets)
    pd = "\n".join(_array(k, v) for k, v in sorted(m.point_data.items()))
    cd = "\n".join(_array(k, v) for k, v in sorted(m.cell_data.items()))
    text = "\n".join([
        '<?xml version="1.0"?>',
        '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">',
        "<UnstructuredGrid>",
        f'<Piece NumberOfPoints="{len(m.points)}" NumberOfCells="{E}">',
        f"<PointData>{pd and chr(10) + pd + chr(10)}</PointData>",
        f"<CellData>{cd and chr(10) + cd + chr(10)}</CellData>",
        "<Points>", _array("Points", m.points), "</Points>",
        "<Cells>",
        _array("connectivity", m.tets.reshape(-1), floats=False),
        _array("offsets", 4 * np.arange(1, E + 1), floats=False),
        _array("types", np.full(E, VTK_TETRA), floats=False, vtype="UInt8"),
        "</Cells>", "</Piece>", "</UnstructuredGrid>", "</VTKFile>", ""])
    atomic_write_text(path, text)


def _values(el, label, fld, dtype):
    if el.get("format", "ascii") != "ascii":
        raise TetError(label, fld, f"format {el.get('format')!r}; only ascii DataArrays are read")
    try:
        a = np.array((el.text or "").split(), dtype=np.float64)
    except ValueError as e:
        raise TetError(label, fld, f"not numbers ({e})") from None
    comps = int(el.get("NumberOfComponents", "1"))
    if comps > 1:
        if a.size % comps:
            raise TetError(label, fld, f"{a.size} values do not fill rows of {comps}")
        a = a.reshape(-1, comps)
    if dtype == "int":
        if not np.all(a == np.round(a)):
            raise TetError(label, fld, "expected integers")
        a = a.astype(np.int64)
    return a


def read_tet(path) -> TetMesh:
    """Read and validate a tet mesh written by write_tet (or any ASCII VTU of tetrahedra)."""
    label = Path(path)
    try:
        root = ET.parse(label).getroot()
    except FileNotFoundError:
        raise TetError(label, "", "missing file") from None
    except ET.ParseError as e:
        raise TetError(label, "", f"not valid XML ({e}); truncated file?") from None
    if root.tag != "VTKFile" or root.get("type") != "UnstructuredGrid":
        raise TetError(label, "VTKFile", f"type {root.get('type')!r}, expected 'UnstructuredGrid'")
    pieces = root.findall("./UnstructuredGrid/Piece")
    if len(pieces) != 1:
        raise TetError(label, "Piece", f"{len(pieces)} pieces, expected 1")
    piece = pieces[0]

    def array(where, name, dtype="float"):
        for el in piece.findall(f"./{where}/DataArray"):
            if el.get("Name") == name:
                return _values(el, label, f"{where}.{name}", dtype)
        raise TetError(label, f"{where}.{name}", "missing array")

    points = array("Points", "Points")
    conn, offsets, types = array("Cells", "connectivity", "int"), array("Cells", "offsets", "int"), \
        array("Cells", "types", "int")
    if np.any(types != VTK_TETRA):
        k = int(np.flatnonzero(types != VTK_TETRA)[0])
        raise TetError(label, "Cells.types", f"cell {k} has VTK type {int(types[k])}, expected {VTK_TETRA} (tetra)")
    if not np.array_equal(offsets, 4 * np.arange(1, len(types) + 1)) or conn.size != 4 * len(types):
        raise TetError(label, "Cells.offsets", "cells are not all 4-point tetrahedra")
    data = {}
    for where in ("PointData", "CellData"):
        data[where] = {el.get("Name"): _values(el, label, f"{where}.{el.get('Name')}", "float")
                       for el in piece.findall(f"./{where}/DataArray")}
    return check_tet(points, conn.reshape(-1, 4), label, data["PointData"], data["CellData"])
