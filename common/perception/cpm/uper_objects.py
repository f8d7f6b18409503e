"""A fast UPER codec for ``PerceivedObjectContainer``, byte-identical to asn1tools.

asn1tools takes several milliseconds to encode or decode a 100-object container (3-8 ms each on the
project machine: pure Python walking the type tree per field). Every PerceivedObject bevsplit sends
has the same shape, so the encoder here writes the container with numpy: each field is a column of
codes with a fixed bit width and a per-object presence mask; the bit matrix of all columns, masked
and read row by row, is the concatenation of the objects' encodings (X.691 unaligned PER: no padding
inside the container).

The decoder reads an object of exactly bevsplit's shape from one integer window (shifts and masks)
and any other object field by field. Together they cover the PerceivedObject components senders
commonly use: objectId, measurementDeltaTime, position (z optional), cartesian velocity (z
optional), angles (z, y, x), the three dimensions, objectAge, objectPerceptionQuality, sensorIdList
and classification with vehicle, VRU and other subclasses, no extensions. Anything else raises
:class:`Unsupported` and the caller falls back to asn1tools. It checks every constraint asn1tools
checks on that subset, so both decoders accept and reject the same bytes.

The bit layouts follow from the CDD types (widths are ceil(log2(range)) per X.691):
PerceivedObject = ext bit, 14 presence bits, then the present components in order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.perception.cpm.errors import CpmDecodeError


class Unsupported(Exception):
    """The container uses components the fast decoder does not cover (use asn1tools)."""


# ObjectClass and VruProfileAndSubprofile alternatives by root index
_CLASS_NAMES = ("vehicleSubClass", "vruSubClass", "groupSubClass", "otherSubClass")
_VRU_NAMES = ("pedestrian", "bicyclistAndLightVruVehicle", "motorcyclist", "animal")


@dataclass(frozen=True)
class ObjectCodes:
    """Integer codes of N perceived objects in bevsplit's shape (all arrays (N,), int64)."""

    object_id: np.ndarray
    delta_time: int
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    z_present: np.ndarray  # bool
    vx: np.ndarray
    vy: np.ndarray
    z_angle: np.ndarray
    dim_z: np.ndarray
    dim_y: np.ndarray
    dim_x: np.ndarray
    quality: np.ndarray
    class_kind: np.ndarray  # ObjectClass index: 0 vehicle, 1 VRU, 3 other
    class_vru_kind: np.ndarray  # VruProfileAndSubprofile index (VRU only)
    class_value: np.ndarray  # the subclass value
    class_confidence: np.ndarray
    coordinate_confidence: int
    speed_confidence: int
    angle_confidence: int
    dimension_confidence: int

    def __len__(self) -> int:
        return len(self.object_id)

    def take(self, index: np.ndarray) -> ObjectCodes:
        fields = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            fields[name] = value[index] if isinstance(value, np.ndarray) else value
        return ObjectCodes(**fields)

    def to_values(self) -> list[dict]:
        """The objects as asn1tools values (the reference the fast encoder is tested against)."""
        out = []
        for i in range(len(self)):
            cc, sc = self.coordinate_confidence, self.speed_confidence
            dc = self.dimension_confidence
            position = {
                "xCoordinate": {"value": int(self.x[i]), "confidence": cc},
                "yCoordinate": {"value": int(self.y[i]), "confidence": cc},
            }
            if self.z_present[i]:
                position["zCoordinate"] = {"value": int(self.z[i]), "confidence": cc}
            kind = int(self.class_kind[i])
            value = int(self.class_value[i])
            if kind == 1:
                object_class = (_CLASS_NAMES[1], (_VRU_NAMES[int(self.class_vru_kind[i])], value))
            else:
                object_class = (_CLASS_NAMES[kind], value)
            out.append(
                {
                    "objectId": int(self.object_id[i]),
                    "measurementDeltaTime": self.delta_time,
                    "position": position,
                    "velocity": (
                        "cartesianVelocity",
                        {
                            "xVelocity": {"value": int(self.vx[i]), "confidence": sc},
                            "yVelocity": {"value": int(self.vy[i]), "confidence": sc},
                        },
                    ),
                    "angles": {
                        "zAngle": {
                            "value": int(self.z_angle[i]),
                            "confidence": self.angle_confidence,
                        }
                    },
                    "objectDimensionZ": {"value": int(self.dim_z[i]), "confidence": dc},
                    "objectDimensionY": {"value": int(self.dim_y[i]), "confidence": dc},
                    "objectDimensionX": {"value": int(self.dim_x[i]), "confidence": dc},
                    "objectPerceptionQuality": int(self.quality[i]),
                    "classification": [
                        {"objectClass": object_class, "confidence": int(self.class_confidence[i])}
                    ],
                }
            )
        return out


# Presence bitmap of bevsplit's objects: objectId, velocity, angles, dimZ, dimY, dimX, quality,
# classification present; acceleration, zAngularVelocity, matrices, objectAge, sensorIdList,
# mapPosition absent.
_PREAMBLE = 0b11010011101010
_COORD_OFFSET = 131072
_VEL_OFFSET = 16383
_DT_OFFSET = 2048


def _columns(c: ObjectCodes) -> list[tuple[np.ndarray, int, np.ndarray | None]]:
    n = len(c)
    one = np.ones(n, dtype=np.int64)

    def const(value: int) -> np.ndarray:
        return one * value

    vru = c.class_kind == 1
    vehicle = c.class_kind == 0
    other = c.class_kind == 3
    cc = const(c.coordinate_confidence - 1)
    return [
        (const(_PREAMBLE), 15, None),  # ext bit 0 + 14 presence bits
        (c.object_id, 16, None),
        (const(c.delta_time + _DT_OFFSET), 12, None),
        (c.z_present.astype(np.int64), 1, None),  # position preamble
        (c.x + _COORD_OFFSET, 18, None),
        (cc, 12, None),
        (c.y + _COORD_OFFSET, 18, None),
        (cc, 12, None),
        (c.z + _COORD_OFFSET, 18, c.z_present),
        (cc, 12, c.z_present),
        (const(0b10), 2, None),  # velocity CHOICE index 1 (cartesian), VelocityCartesian no z
        (c.vx + _VEL_OFFSET, 15, None),
        (const(c.speed_confidence - 1), 7, None),
        (c.vy + _VEL_OFFSET, 15, None),
        (const(c.speed_confidence - 1), 7, None),
        (const(0), 2, None),  # angles preamble: no y, no x
        (c.z_angle, 12, None),
        (const(c.angle_confidence - 1), 7, None),
        (c.dim_z - 1, 8, None),
        (const(c.dimension_confidence - 1), 5, None),
        (c.dim_y - 1, 8, None),
        (const(c.dimension_confidence - 1), 5, None),
        (c.dim_x - 1, 8, None),
        (const(c.dimension_confidence - 1), 5, None),
        (c.quality, 4, None),
        (const(0), 3, None),  # classification: one entry
        (c.class_kind, 3, None),  # ObjectClass: ext bit 0 + 2-bit index
        (c.class_value, 4, vehicle),
        (c.class_vru_kind, 3, vru),  # VruProfileAndSubprofile: ext bit 0 + 2-bit index
        (c.class_value, 4, vru),
        (c.class_value, 8, other),
        (c.class_confidence - 1, 7, None),
    ]


def _bit_matrix(codes: ObjectCodes) -> tuple[np.ndarray, np.ndarray]:
    """(bits (N, W) uint8, mask (N, W) bool) of all columns side by side."""
    cols = _columns(codes)
    n = len(codes)
    width = sum(w for _, w, _ in cols)
    bits = np.empty((n, width), dtype=np.uint8)
    mask = np.ones((n, width), dtype=bool)
    at = 0
    for values, w, present in cols:
        shifts = np.arange(w - 1, -1, -1, dtype=np.int64)
        bits[:, at : at + w] = (values[:, None] >> shifts) & 1
        if present is not None:
            mask[:, at : at + w] = present[:, None]
        at += w
    return bits, mask


def object_bit_lengths(codes: ObjectCodes) -> np.ndarray:
    """Exact UPER size in bits of each object."""
    _, mask = _bit_matrix(codes)
    return mask.sum(axis=1)


def encode_container(codes: ObjectCodes, number_of_perceived_objects: int) -> bytes:
    """UPER ``PerceivedObjectContainer`` with all ``codes`` (at most 255) as perceivedObjects."""
    n = len(codes)
    if not 0 <= n <= 255:
        raise ValueError(f"{n} objects: a container holds at most 255")
    # container ext bit, numberOfPerceivedObjects (8), PerceivedObjects ext bit, count (8)
    head = (number_of_perceived_objects << 9) | n
    head_bits = (head >> np.arange(17, -1, -1)) & 1
    if n:
        bits, mask = _bit_matrix(codes)
        body = bits[mask]
    else:
        body = np.zeros(0, dtype=np.uint8)
    return np.packbits(np.concatenate([head_bits.astype(np.uint8), body])).tobytes()


def _check(value: int, hi: int, what: str) -> int:
    if value > hi:
        raise CpmDecodeError(f"perceived object container: {what} {value} above its maximum {hi}")
    return value


def _coordinate(b: str, p: int) -> dict:
    return {
        "value": int(b[p : p + 18], 2) - _COORD_OFFSET,
        "confidence": int(b[p + 18 : p + 30], 2) + 1,
    }


def _velocity(b: str, p: int) -> dict:
    value = _check(int(b[p : p + 15], 2), 32766, "velocity code") - _VEL_OFFSET
    confidence = _check(int(b[p + 15 : p + 22], 2) + 1, 127, "speed confidence")
    return {"value": value, "confidence": confidence}


def _angle(b: str, p: int) -> dict:
    value = _check(int(b[p : p + 12], 2), 3601, "angle")
    return {
        "value": value,
        "confidence": _check(int(b[p + 12 : p + 19], 2) + 1, 127, "angle confidence"),
    }


def _dimension(b: str, p: int) -> dict:
    return {"value": int(b[p : p + 8], 2) + 1, "confidence": int(b[p + 8 : p + 13], 2) + 1}


_SHAPE_HEAD = "0" + format(_PREAMBLE, "014b")
_WINDOW = 320  # bits: more than an object of bevsplit's shape has after its 15-bit head (<= 250)
_CLASS_VALUE_BITS = (4, 7, 0, 8)  # by ObjectClass index; groupSubClass is not bevsplit's shape


def _bevsplit_object(b: str, p: int) -> tuple[dict, int] | None:
    """An object of exactly the shape bevsplit sends, read from one integer window; None if the
    object has another shape (the general reader then takes it)."""
    if b[p : p + 15] != _SHAPE_HEAD:
        return None
    window = b[p + 15 : p + 15 + _WINDOW]
    n = len(window)
    w = int(window, 2) if window else 0

    def f(at: int, width: int) -> int:
        return (w >> (n - at - width)) & ((1 << width) - 1)

    z_present = f(28, 1)
    at = 29 + 60 + 30 * z_present
    # velocity: cartesian, no z; angles: z only; one classification entry, not an extension
    if n < at + 116 or f(at, 2) != 0b10 or f(at + 46, 2) or f(at + 110, 4):
        return None
    coord = _COORD_OFFSET
    position = {
        "xCoordinate": {"value": f(29, 18) - coord, "confidence": f(47, 12) + 1},
        "yCoordinate": {"value": f(59, 18) - coord, "confidence": f(77, 12) + 1},
    }
    if z_present:
        position["zCoordinate"] = {"value": f(89, 18) - coord, "confidence": f(107, 12) + 1}
    vx, vxc, vy, vyc = f(at + 2, 15), f(at + 17, 7), f(at + 24, 15), f(at + 39, 7)
    angle, angle_conf = f(at + 48, 12), f(at + 60, 7)
    if vx > 32766 or vy > 32766 or vxc > 126 or vyc > 126 or angle > 3601 or angle_conf > 126:
        return None  # the general reader raises the precise error
    kind = f(at + 114, 2)
    at += 116
    width = _CLASS_VALUE_BITS[kind]
    if width == 0 or n < at + width + 7:
        return None
    if kind == 0:
        value = f(at, 4)
        if value > 14:
            return None
        object_class: tuple = ("vehicleSubClass", value)
    elif kind == 1:
        if f(at, 1):
            return None
        object_class = ("vruSubClass", (_VRU_NAMES[f(at + 1, 2)], f(at + 3, 4)))
    else:
        object_class = ("otherSubClass", f(at, 8))
    at += width
    if f(at, 7) > 100:
        return None
    obj = {
        "objectId": f(0, 16),
        "measurementDeltaTime": f(16, 12) - _DT_OFFSET,
        "position": position,
        "velocity": (
            "cartesianVelocity",
            {
                "xVelocity": {"value": vx - _VEL_OFFSET, "confidence": vxc + 1},
                "yVelocity": {"value": vy - _VEL_OFFSET, "confidence": vyc + 1},
            },
        ),
        "angles": {"zAngle": {"value": angle, "confidence": angle_conf + 1}},
    }
    d = 29 + 60 + 30 * z_present + 67
    obj["objectDimensionZ"] = {"value": f(d, 8) + 1, "confidence": f(d + 8, 5) + 1}
    obj["objectDimensionY"] = {"value": f(d + 13, 8) + 1, "confidence": f(d + 21, 5) + 1}
    obj["objectDimensionX"] = {"value": f(d + 26, 8) + 1, "confidence": f(d + 34, 5) + 1}
    obj["objectPerceptionQuality"] = f(d + 39, 4)
    obj["classification"] = [{"objectClass": object_class, "confidence": f(at, 7) + 1}]
    return obj, p + 15 + at + 7


def _object(b: str, p: int) -> tuple[dict, int]:
    """One PerceivedObject from bit position ``p`` of the bit string ``b``; returns the end."""
    if b[p] == "1":
        raise Unsupported("PerceivedObject extension")
    presence = b[p + 1 : p + 15]
    p += 15
    if presence[2] == "1" or presence[4] == "1" or presence[5] == "1" or presence[13] == "1":
        raise Unsupported("acceleration, zAngularVelocity, correlation matrices or mapPosition")
    obj: dict = {}
    if presence[0] == "1":
        obj["objectId"] = int(b[p : p + 16], 2)
        p += 16
    obj["measurementDeltaTime"] = int(b[p : p + 12], 2) - _DT_OFFSET
    z_present = b[p + 12] == "1"
    p += 13
    position = {"xCoordinate": _coordinate(b, p), "yCoordinate": _coordinate(b, p + 30)}
    p += 60
    if z_present:
        position["zCoordinate"] = _coordinate(b, p)
        p += 30
    obj["position"] = position
    if presence[1] == "1":
        if b[p] != "1":
            raise Unsupported("polar velocity")
        vz = b[p + 1] == "1"
        velocity = {"xVelocity": _velocity(b, p + 2), "yVelocity": _velocity(b, p + 24)}
        p += 46
        if vz:
            velocity["zVelocity"] = _velocity(b, p)
            p += 22
        obj["velocity"] = ("cartesianVelocity", velocity)
    if presence[3] == "1":
        has_y, has_x = b[p] == "1", b[p + 1] == "1"
        angles = {"zAngle": _angle(b, p + 2)}
        p += 21
        if has_y:
            angles["yAngle"] = _angle(b, p)
            p += 19
        if has_x:
            angles["xAngle"] = _angle(b, p)
            p += 19
        obj["angles"] = angles
    for i, name in ((6, "objectDimensionZ"), (7, "objectDimensionY"), (8, "objectDimensionX")):
        if presence[i] == "1":
            obj[name] = _dimension(b, p)
            p += 13
    if presence[9] == "1":
        obj["objectAge"] = int(b[p : p + 11], 2)
        p += 11
    if presence[10] == "1":
        obj["objectPerceptionQuality"] = int(b[p : p + 4], 2)
        p += 4
    if presence[11] == "1":
        if b[p] == "1":
            raise Unsupported("sensorIdList extension")
        count = int(b[p + 1 : p + 8], 2) + 1
        p += 8
        obj["sensorIdList"] = [int(b[p + 8 * k : p + 8 * k + 8], 2) for k in range(count)]
        p += 8 * count
    if presence[12] == "1":
        entries = []
        count = int(b[p : p + 3], 2) + 1
        p += 3
        for _ in range(count):
            if b[p] == "1":
                raise Unsupported("ObjectClass extension")
            kind = int(b[p + 1 : p + 3], 2)
            p += 3
            if kind == 0:
                value = _check(int(b[p : p + 4], 2), 14, "vehicleSubClass")
                object_class = ("vehicleSubClass", value)
                p += 4
            elif kind == 1:
                if b[p] == "1":
                    raise Unsupported("VruProfileAndSubprofile extension")
                profile = _VRU_NAMES[int(b[p + 1 : p + 3], 2)]
                object_class = ("vruSubClass", (profile, int(b[p + 3 : p + 7], 2)))
                p += 7
            elif kind == 3:
                object_class = ("otherSubClass", int(b[p : p + 8], 2))
                p += 8
            else:
                raise Unsupported("groupSubClass")
            confidence = _check(int(b[p : p + 7], 2) + 1, 101, "classification confidence")
            p += 7
            entries.append({"objectClass": object_class, "confidence": confidence})
        obj["classification"] = entries
    return obj, p


def decode_container(data: bytes) -> dict:
    """Decode a ``PerceivedObjectContainer`` like asn1tools does; :class:`Unsupported` if outside
    the covered subset, :class:`CpmDecodeError` if malformed or truncated."""
    n_bits = 8 * len(data)
    b = format(int.from_bytes(data, "big"), f"0{n_bits}b") if data else ""
    truncated = CpmDecodeError("perceived object container: out of data (truncated)")
    if n_bits < 18:
        raise truncated
    if b[0] == "1":
        raise Unsupported("PerceivedObjectContainer extension")
    number = int(b[1:9], 2)
    if b[9] == "1":
        raise Unsupported("PerceivedObjects size extension")
    count = int(b[10:18], 2)
    p = 18
    objects = []
    try:
        for _ in range(count):
            fast = _bevsplit_object(b, p)
            obj, p = fast if fast is not None else _object(b, p)
            if p > n_bits:
                raise truncated
            objects.append(obj)
    except (ValueError, IndexError) as exc:  # a slice past the end: int("") or b[p]
        if isinstance(exc, CpmDecodeError):
            raise
        raise truncated from None
    return {"numberOfPerceivedObjects": number, "perceivedObjects": objects}
