"""A seed for fTetWild, whose pytetwild build draws its seeds from the hardware.

fTetWild (pytetwild 0.4.2) shuffles the input faces and the Delaunay points with generators
seeded by `std::random_device` (rdrand), so two runs on the same surface give different meshes
(wildmeshing/fTetWild issue #72). It calls `random_device::_M_getval` through its own
procedure-linkage slot; `seed` points that slot at a counter hashed with the seed, and resets the
function-local generator of `floatTetWild::Random::next` so each run restarts it. Some other
state of the library still carries over from one run to the next in a process (the same seed
then gives the same element count, points 1e-10 m apart), so ddsim.tetrahedralize.fetwild runs
each mesh in a forked child: the same surface, parameters and seed give the same bytes.
Nothing outside pytetwild's module changes. A build without that slot (or whose slot is not writable) is left alone and
`seed` says why.
"""
from __future__ import annotations

import ctypes
import functools
import os
import struct

GETVAL = b"_ZNSt13random_device9_M_getvalEv"       # unsigned std::random_device::_M_getval()
GUARD = "_ZGVZN12floatTetWild6Random4nextEiiE3gen"  # guard of Random::next's static mt19937
_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)
_state = {"installed": None, "seed": 0, "count": 0}


def jump_slot(path: str, symbol: bytes) -> int | None:
    """Offset from the load base of the GOT slot that the ELF64 object at `path` jumps through
    for `symbol` (a JUMP_SLOT or GLOB_DAT relocation), or None."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        return None
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    # Elf64_Shdr: name, type, flags, addr, offset, size, link, info, addralign, entsize
    secs = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]

    def cstr(at):
        return data[at:data.index(b"\0", at)]
    by_name = {cstr(secs[shstrndx][4] + s[0]): s for s in secs}
    dynsym, dynstr = by_name.get(b".dynsym"), by_name.get(b".dynstr")
    if dynsym is None or dynstr is None:
        return None
    for rel in (b".rela.plt", b".rela.dyn"):
        s = by_name.get(rel)
        for k in range(s[5] // 24 if s else 0):
            offset, info, _ = struct.unpack_from("<QQq", data, s[4] + 24 * k)
            name_at, = struct.unpack_from("<I", data, dynsym[4] + 24 * (info >> 32))
            if (info & 0xFFFFFFFF) in (6, 7) and cstr(dynstr[4] + name_at) == symbol:   # GLOB_DAT, JUMP_SLOT
                return offset
    return None


def _mappings(path: str):
    real = os.path.realpath(path)
    with open("/proc/self/maps") as f:
        for line in f:
            p = line.split()
            if len(p) >= 6 and os.path.realpath(p[5]) == real:
                lo, hi = (int(x, 16) for x in p[0].split("-"))
                yield lo, hi, p[1], int(p[2], 16)


def _next(this) -> int:
    """splitmix64 of (seed, call number), truncated to the 32 bits random_device gives."""
    _state["count"] += 1
    z = (_state["seed"] * 0x9E3779B97F4A7C15 + _state["count"] * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return (z ^ (z >> 31)) & 0xFFFFFFFF


@functools.cache
def _locate():
    """(address of the random_device slot, Random::next's guard) in pytetwild's module, or why not.
    Cached: reading the 8 MB module takes ~0.2 s, and a forked child inherits the answer."""
    import pytetwild.PyfTetWildWrapper as wrapper
    so = wrapper.__file__
    name = os.path.basename(so)
    offset = jump_slot(so, GETVAL)
    if offset is None:
        return f"{name} has no slot for std::random_device"
    maps = list(_mappings(so))
    base = next((lo for lo, _, _, off in maps if off == 0), None)
    if base is None:
        return f"{name} is not mapped"
    at = base + offset
    if not any(lo <= at < hi and "w" in perms for lo, hi, perms, _ in maps):
        return f"{name}: the random_device slot is read-only (full RELRO)"
    try:
        guard = ctypes.c_uint64.in_dll(ctypes.CDLL(so), GUARD)
    except ValueError:
        return f"{name} has no {GUARD}"
    return at, guard


def check() -> str | None:
    """None when fTetWild can be seeded in this build, else why not (changes nothing)."""
    found = _locate()
    return found if isinstance(found, str) else None


def seed(value: int) -> str | None:
    """Seed fTetWild's next run with `value`: None when seeded, else why it could not be."""
    if _state["installed"] is None:
        found = _locate()
        if isinstance(found, str):
            _state["installed"] = found
        else:
            at, guard = found
            callback = _CALLBACK(_next)
            ctypes.c_void_p.from_address(at).value = ctypes.cast(callback, ctypes.c_void_p).value
            _state.update(installed=True, callback=callback, guard=guard)   # the callback outlives every run
    if _state["installed"] is not True:
        return _state["installed"]
    _state["seed"], _state["count"] = int(value) & 0xFFFFFFFFFFFFFFFF, 0
    _state["guard"].value = 0          # Random::next constructs its mt19937 again on its next call
    return None
