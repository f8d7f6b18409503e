"""``bevsplit cpm encode|decode``: detections JSON <-> ETSI CPM (UPER) files.

asn1tools and numpy are imported inside the commands so that ``bevsplit --help`` stays fast (the CPM
codec compiles the ASN.1 modules when imported).
"""

from __future__ import annotations

import json
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import typer
from pydantic import ValidationError

from bevsplit.tool_settings import CpmDecodeSettings, CpmEncodeSettings
from common.cli.errors import fail
from common.cli.files import check_output, write_output
from common.cli.options import node_command
from common.inputs import InputFileError, load_json, read_bytes

app = typer.Typer(
    name="cpm",
    help="Encode detections as ETSI Collective Perception Messages (UPER) and decode them.",
    no_args_is_help=True,
    add_completion=False,
)


def _parse_time(text: str | None) -> datetime:
    if text is None:
        return datetime.now(UTC)
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        fail(f"--time {text!r} is not an ISO 8601 date-time")
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return when


@app.command("encode")
@node_command(CpmEncodeSettings, "cpm encode")
def encode(settings: CpmEncodeSettings) -> None:
    """Encode a JSON list of ego-frame boxes as one CPM (or its segments)."""
    s, detections, out = settings, settings.detections, settings.out
    check_output(out, "--out")
    # lazy: the CPM modules take a tenth of a second or more to import, which --help need not
    # wait for.
    from common.perception.cpm import CpmEncodeError, StationState, encode_cpm
    from common.perception.detections import DetectionError, Detections

    try:
        records = load_json(detections)  # a regular file, bounded, strict (no NaN, no depth)
    except InputFileError as exc:
        fail(f"cannot read detections: {exc}")
    if not isinstance(records, list):
        fail(f"{detections}: expected a JSON list of objects, got {type(records).__name__}")
    try:
        dets = Detections.from_records(records)
        station = StationState(
            station_id=s.station_id,
            latitude_deg=s.lat,
            longitude_deg=s.lon,
            altitude_m=s.alt,
            heading_deg=s.heading,
            reference_time=_parse_time(s.time),
        )
        segments = encode_cpm(dets, station, max_bytes=s.max_bytes)
    except (DetectionError, CpmEncodeError) as exc:
        fail(str(exc))
    except ValidationError as exc:
        fail(f"invalid station state: {exc}")
    paths = [out] + [out.with_name(f"{out.name}.{i}") for i in range(2, len(segments) + 1)]
    for path in paths:
        check_output(path, "--out")
    for path, data in zip(paths, segments, strict=True):
        write_output(path, data, "--out")
    sizes = ", ".join(f"{p} ({len(d)} B)" for p, d in zip(paths, segments, strict=True))
    typer.echo(f"{len(dets)} objects -> {len(segments)} CPM segment(s): {sizes}")


def _jsonable(value: Any) -> Any:
    """asn1tools values -> JSON: CHOICE (name, value) -> {name: value}, bytes -> hex."""
    if isinstance(value, dict):
        return {k: _jsonable(x) for k, x in value.items()}
    if isinstance(value, list):
        return [_jsonable(x) for x in value]
    if isinstance(value, tuple):
        if len(value) == 2 and isinstance(value[0], str):
            return {value[0]: _jsonable(value[1])}
        if len(value) == 2 and isinstance(value[0], bytes):  # BIT STRING
            return {"bits": value[0].hex(), "length": value[1]}
        return [_jsonable(x) for x in value]
    if isinstance(value, (bytes, bytearray)):
        return bytes(value).hex()
    if isinstance(value, float) and value != value:
        return None
    return value


def decoded_to_json(decoded: Any) -> dict[str, Any]:
    """A :class:`common.perception.cpm.DecodedCpm` as a JSON-ready dict."""
    station = decoded.station.model_dump(mode="json")
    raw = _jsonable(decoded.raw)
    for wrapped in raw["payload"]["cpmContainers"]:
        wrapped["decoded"] = _jsonable(decoded.containers.get(wrapped["containerId"]))
    ego = decoded.detections.to_records()
    objects = []
    for i, (obj, box) in enumerate(zip(decoded.objects, ego, strict=True)):
        objects.append(
            {
                "objectId": int(decoded.object_ids[i]),
                "raw": _jsonable(obj),
                "ego": {k: _jsonable(x) for k, x in box.items()},
            }
        )
    return {
        "station": station,
        "heading_available": decoded.heading_available,
        "reference_time_its": decoded.reference_time_its,
        "segment": list(decoded.segment) if decoded.segment else None,
        "number_of_perceived_objects": decoded.number_of_perceived_objects,
        "message": raw,
        "perceived_objects": objects,
    }


@app.command("decode")
@node_command(CpmDecodeSettings, "cpm decode")
def decode(
    settings: CpmDecodeSettings,
    file: Path = typer.Argument(..., help="A CPM (UPER) file."),
) -> None:
    """Print a decoded CPM: a summary, or with --json the raw ASN.1 values and ego-frame boxes."""
    from common.perception.cpm import MAX_CPM_BYTES, CpmDecodeError, decode_cpm  # lazy: as above

    try:
        data = read_bytes(file, MAX_CPM_BYTES)  # a regular file: a FIFO or device is refused
    except InputFileError as exc:
        fail(f"cannot read the CPM: {exc} (the CPM limit is {MAX_CPM_BYTES} bytes)")
    try:
        decoded = decode_cpm(data)
    except CpmDecodeError as exc:
        fail(f"{file}: {exc}")
    if settings.as_json:
        json.dump(decoded_to_json(decoded), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return
    s = decoded.station
    seg = f", segment {decoded.segment[1]}/{decoded.segment[0]}" if decoded.segment else ""
    typer.echo(
        f"CPM from station {s.station_id} at {s.reference_time.isoformat()} "
        f"(TimestampIts {decoded.reference_time_its}){seg}"
    )
    typer.echo(
        f"reference position {s.latitude_deg:.7f}, {s.longitude_deg:.7f}"
        + (f", altitude {s.altitude_m:.2f} m" if s.altitude_m is not None else "")
        + (f", heading {s.heading_deg:.1f} deg" if decoded.heading_available else ", no heading")
    )
    ids = sorted(decoded.containers)
    typer.echo(
        f"containers {ids}; {len(decoded.objects)} perceived objects "
        f"(numberOfPerceivedObjects {decoded.number_of_perceived_objects})"
    )
    for oid, box in zip(decoded.object_ids.tolist(), decoded.detections.to_records(), strict=True):
        typer.echo(
            f"  id {oid:5d} {box['label']:>20s} score {box['score']:.2f} "
            f"x {box['x']:8.2f} y {box['y']:8.2f} z {box['z']:6.2f} "
            f"w {box['w']:5.1f} l {box['l']:5.1f} h {box['h']:5.1f} "
            f"yaw {box['yaw']:6.3f} vx {box['vx']:7.2f} vy {box['vy']:7.2f}"
        )
