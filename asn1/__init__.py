"""The project's ASN.1 modules (ETSI CPM and the parts of the ETSI ITS CDD they use).

The files ship as package data. :func:`module_paths` lists them in dependency order (CDD first),
ready for ``asn1tools.compile_files``.
"""

from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent

MODULE_FILES: tuple[str, ...] = (
    "etsi_its_cdd.asn",
    "cpm_originating_station_containers.asn",
    "cpm_sensor_information_container.asn",
    "cpm_perception_region_container.asn",
    "cpm_perceived_object_container.asn",
    "cpm_pdu_descriptions.asn",
)


def module_paths() -> list[Path]:
    """Paths of the project's ASN.1 module files (ETSI-ITS-CDD subset and the five CPM modules)."""
    paths = [_HERE / name for name in MODULE_FILES]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"ASN.1 module files missing from the asn1 package: {missing}")
    return paths
