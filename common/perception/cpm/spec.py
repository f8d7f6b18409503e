"""The compiled ASN.1 specification (asn1tools, UPER), compiled once per process.

asn1tools (0.169) mis-compiles two PER-visible constraints of ETSI-ITS-CDD that are written as a
constraint on a referenced type inside a component:

- ``ObjectClass.vehicleSubClass  TrafficParticipantType (unknown|passengerCar..tram|agricultural)``:
  asn1tools keeps only the first value (``unknown``) and encodes the integer in 0 bits. X.691 makes
  the effective constraint the union's bounds, 0..14, i.e. a 4-bit field.
- ``PolygonalShape.polygon  SequenceOfCartesianPosition3d (SIZE(3..16,...))``: asn1tools uses the
  referenced type's SIZE(1..16,...) instead of the component's SIZE(3..16,...).

:func:`fix_parsed` rewrites those two components in the parsed modules (to the equivalent
PER-visible constraint) before compiling, so that the bytes are those of the standard. It applies to
any set of modules that define these types: the project's and, in the tests, the official ones. The
value set of ``vehicleSubClass`` (not the 0..14 range) is enforced by the encoder and the decoder.
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path
from typing import Any

from asn1 import module_paths

CDD_MODULE = "ETSI-ITS-CDD"
VEHICLE_SUBCLASS_RANGE = (0, 14)
POLYGON_SIZE = (3, 16)


def fix_parsed(parsed: dict[str, Any]) -> dict[str, Any]:
    """Rewrite the components asn1tools mis-compiles (see the module docstring); in place."""
    types = parsed.get(CDD_MODULE, {}).get("types", {})
    object_class = types.get("ObjectClass")
    if object_class is not None:
        for member in object_class["members"]:
            if member is not None and member.get("name") == "vehicleSubClass":
                member["restricted-to"] = [VEHICLE_SUBCLASS_RANGE]
    polygonal = types.get("PolygonalShape")
    if polygonal is not None:
        for i, member in enumerate(polygonal["members"]):
            if member is not None and member.get("name") == "polygon":
                polygonal["members"][i] = {
                    "type": "SEQUENCE OF",
                    "element": {"type": "CartesianPosition3d"},
                    "size": [POLYGON_SIZE, None],
                    "name": "polygon",
                }
    return parsed


def compile_modules(paths: Iterable[Path | str]) -> Any:
    """Parse, fix (:func:`fix_parsed`) and compile ASN.1 module files for UPER."""
    import asn1tools

    parsed = asn1tools.parse_files([str(p) for p in paths], encoding="latin-1")
    return asn1tools.compile_dict(fix_parsed(parsed), "uper")


@lru_cache(maxsize=1)
def cpm_spec() -> Any:
    """The project's CPM modules compiled for UPER (once per process)."""
    return compile_modules(module_paths())
