"""The compiled loops of :mod:`speedopt.firmware` (``kernel.c``), loaded with ctypes.

``line_caps``, ``line_caps_two`` and ``line_holds`` (the acceleration caps of written lines, and
whether accelerations hold on them; ``line_caps_two`` with the four drives in AVX2 vectors where the
processor has them, :func:`caps_vectors`, :class:`~speedopt.firmware.encode._LineLoads`; ``line_table``
its table of path coefficients, ``line_points`` the points it is evaluated at), ``line_speeds``
(the profile's speeds along written lines), ``band_pieces`` (the collinear cuts of
:func:`~speedopt.firmware.encode.band_split`), ``cut_pieces`` (the pieces of cut lines,
:meth:`~speedopt.firmware.encode.ChainEncoder._pieces`),
``written_points`` (points as written, :meth:`~speedopt.firmware.encode.ChainEncoder._written`),
``junction_forward``, ``flush_current`` and ``klipper_profile`` (Klipper's look-ahead,
:mod:`speedopt.firmware.klipper`), ``junction_table`` (its move set-up and junction caps for the
encoder's rows, :meth:`~speedopt.firmware.encode.ChainEncoder._junctions`),
``level_plan`` (the end pieces' levels, :class:`~speedopt.firmware.encode.ChainEncoder`),
``release_rounds`` (a release's rounds of those, with the checks,
:meth:`~speedopt.firmware.encode.ChainEncoder._rounds`), ``group_lines`` (the written
lines of a group of moves: their points, band splits, speeds and lengths,
:meth:`~speedopt.firmware.encode.ChainEncoder._group`), ``inside_arcs`` (which points lie on
blends, :func:`~speedopt.firmware.encode.inside_arcs`), ``release_rows`` (the E, start points,
restarts and motion of a release's rows, :meth:`~speedopt.firmware.encode.ChainEncoder._rows`),
``polygon_points`` and ``polygon_place`` (the blends' circumscribed polygons,
:func:`~speedopt.firmware.encode.polygon_vertices`, numpy's arccos, arctan, cos and sin between them):
the loop forms of numpy and Python code that stays the reference and the fallback, with the same
operations in the same order (built without fast-math and without fused multiply-adds).  The
source is compiled once with the system C compiler and cached on disk like the TOPP-RA kernel
(:func:`speedopt.numeric.cached_library`).  Without a compiler, or with
``SPEEDOPT_FIRMWARE_KERNEL=0``, :func:`load_kernel` returns None and the callers use the reference.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from ..numeric import NUMPY_SUM, VECTOR_CHOICE, CKernel, array_pointer

SOURCE = Path(__file__).with_name("kernel.c")


def _declare(lib: ctypes.CDLL) -> None:
    dp, bp = array_pointer(np.float64), array_pointer(np.uint8)
    lib.line_caps.restype = None
    lib.line_caps.argtypes = [ctypes.c_long, *[dp] * 4, *[ctypes.c_double] * 9, dp, bp]
    ip = array_pointer(np.intp)
    lib.line_caps_two.restype = ctypes.c_long
    lib.line_caps_two.argtypes = [ctypes.c_long, ctypes.c_long, ip, *[dp] * 5, *[ctypes.c_double] * 9, dp, dp]
    lib.line_tanh_flat.restype = ctypes.c_int
    lib.line_tanh_flat.argtypes = []
    lib.line_caps_vectors.restype = ctypes.c_int
    lib.line_caps_vectors.argtypes = [ctypes.c_int]
    lib.line_holds.restype = ctypes.c_long
    lib.line_holds.argtypes = [ctypes.c_long, ctypes.c_long, ip, ip, *[dp] * 6, *[ctypes.c_double] * 9, bp]
    lib.line_table.restype = None
    lib.line_table.argtypes = [ctypes.c_long, *[dp] * 9]
    lib.cut_pieces.restype = ctypes.c_long
    lib.cut_pieces.argtypes = [ctypes.c_long, ctypes.c_long, ip, *[dp] * 17, *[ctypes.c_double] * 5,
                               ctypes.c_long, ctypes.c_long, *[dp] * 8, ip, dp, dp, ip, ip]
    lib.cut_pieces_packed.restype = ctypes.c_long
    lib.cut_pieces_packed.argtypes = [ctypes.c_long, ctypes.c_long, ip, *[dp] * 15, *[ctypes.c_double] * 5,
                                      ctypes.c_long, ctypes.c_long, dp, ip]
    lib.release_rounds.restype = ctypes.c_long
    lib.release_rounds.argtypes = [ctypes.c_long, *[dp] * 7, ip, bp, dp, ctypes.c_long, ctypes.c_double,
                                   ctypes.c_double, ctypes.c_int, ctypes.c_int, ctypes.c_long, ctypes.c_long,
                                   ctypes.c_long, ctypes.c_long, array_pointer(np.uintp), ip, dp]
    lib.band_pieces.restype = ctypes.c_long
    lib.band_pieces.argtypes = [ctypes.c_long, *[dp] * 6, ip, bp, ip, ip, bp, ctypes.c_long, ip, dp, ctypes.c_double,
                                ctypes.c_long, *[dp] * 6, ip, bp]
    lib.line_points.restype = ctypes.c_long
    lib.line_points.argtypes = [ctypes.c_long, dp, dp, ctypes.c_double, ctypes.c_double, ctypes.c_long, dp, dp, dp,
                                ip]
    lib.line_speeds.restype = ctypes.c_int
    lib.line_speeds.argtypes = [ctypes.c_long, dp, dp, ctypes.c_long, *[dp] * 6]
    lib.written_points.restype = None
    lib.written_points.argtypes = [ctypes.c_long, dp, dp, dp]
    lib.flush_current.restype = None
    lib.flush_current.argtypes = [ctypes.c_long, *[dp] * 8, bp]
    lib.junction_forward.restype = None
    lib.junction_forward.argtypes = [ctypes.c_long, dp, dp, dp, bp, dp, dp]
    lib.level_plan.restype = None
    lib.level_plan.argtypes = [ctypes.c_long, dp, dp, dp, bp, ctypes.c_long, ctypes.c_double, ctypes.c_int, dp]
    lib.junction_table.restype = None
    lib.junction_table.argtypes = [ctypes.c_long, *[dp] * 6, *[ctypes.c_double] * 9, *[dp] * 3]
    lib.group_lines.restype = ctypes.c_long
    lib.group_lines.argtypes = [ctypes.c_long, dp, bp, dp, ctypes.c_long, dp, dp, dp, ctypes.c_int, dp, dp,
                                ctypes.c_double, ctypes.c_double, ctypes.c_long, dp, dp, ctypes.c_long, ip,
                                ctypes.c_double, ctypes.c_double, ctypes.c_long, ctypes.c_long, dp, ip, bp, dp, dp, ip,
                                bp, ip, dp, dp, ip]
    lib.inside_arcs.restype = None
    lib.inside_arcs.argtypes = [ctypes.c_long, dp, ctypes.c_double, ctypes.c_long, dp, dp, array_pointer(np.int8), dp,
                                dp, ip, ip, ip, ctypes.c_long, bp]
    lib.release_rows.restype = None
    lib.release_rows.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_long, ip, dp, ctypes.c_long, ip, dp, dp, dp,
                                 dp, dp, ctypes.c_double, dp, dp, bp]
    lib.polygon_points.restype = ctypes.c_long
    lib.polygon_points.argtypes = [ctypes.c_long, array_pointer(np.int8), ctypes.c_long, *[dp] * 5, ctypes.c_int,
                                   *[ctypes.c_double] * 3, dp, dp, dp, ip, ctypes.c_int, ctypes.c_long, *[dp] * 4, ip]
    lib.polygon_place.restype = None
    lib.polygon_place.argtypes = [ctypes.c_long, ip, *[dp] * 10, ctypes.c_double, dp]
    lib.klipper_profile.restype = ctypes.c_int
    lib.klipper_profile.argtypes = [ctypes.c_long, dp, dp, dp, bp, ctypes.c_long, ctypes.c_double, ctypes.c_int,
                                    ctypes.c_int, dp, dp, dp]


def caps_vectors(lib: ctypes.CDLL, want: bool | None = None) -> bool:
    """Which code ``line_caps_two`` runs: None the default (the four drives in AVX2 vectors where
    the processor has them), False the scalar code, True the vectors where the processor has them.
    Returns whether the vectors are in effect (the tests run both and compare them bit for bit)."""
    return bool(lib.line_caps_vectors(-1 if want is None else int(want)))


KERNEL = CKernel(SOURCE, "firmware_kernel", "SPEEDOPT_FIRMWARE_KERNEL", _declare, "the reference code is used",
                 prelude=(NUMPY_SUM, VECTOR_CHOICE))


HELD: list = []  # the answer of load_kernel while a caller holds it (see hold_kernel)


def hold_kernel() -> None:
    """Until :func:`release_kernel`, :func:`load_kernel` answers what it answers now without
    reading the switch again (the encoder's release asks some ten times: one reading for all)."""
    HELD[:] = [load_kernel()]


def release_kernel() -> None:
    """:func:`load_kernel` reads the switch again."""
    HELD.clear()


def load_kernel():
    """The loaded library, or None (no compiler, failed build, or disabled); tried once.  The
    switch is read on every call, except while it is held (:func:`hold_kernel`)."""
    if HELD:
        return HELD[0]
    return KERNEL.load()
