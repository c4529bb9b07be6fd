"""ddsim.io: every file format of ddsim, one reader and one writer each.

Readers validate and raise FormatError (a ValueError) naming the file and the
field; writers validate first and write atomically. No pickle. See docs/formats.md.
"""
from .bundle import UNITS, Bundle, Clip, Cord, Markers, Probe, Support, Tracked
from .bundle_io import (BundleError, FormatError, describe_bundle, find_bundles, read_bundle,
                        validate_bundle, write_bundle)
from .tet import TetError, TetMesh, read_tet, write_tet
from .results import (best_model, read_fit, read_posterior, read_validation, write_fit,
                      write_posterior, write_validation)

__all__ = [
    "UNITS", "Bundle", "Clip", "Cord", "Markers", "Probe", "Support", "Tracked",
    "BundleError", "FormatError", "describe_bundle", "find_bundles", "read_bundle",
    "validate_bundle", "write_bundle",
    "TetError", "TetMesh", "read_tet", "write_tet",
    "best_model", "read_fit", "read_posterior", "read_validation", "write_fit",
    "write_posterior", "write_validation",
]
