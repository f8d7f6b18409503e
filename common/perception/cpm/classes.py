"""nuScenes detection classes <-> the CDD's ``ObjectClass``.

Encoding (one class per object, with the detection score as the confidence):

==================== ==========================================================
nuScenes class       ObjectClass
==================== ==========================================================
car                  vehicleSubClass passengerCar (5)
truck                vehicleSubClass heavyTruck (8)
construction_vehicle vehicleSubClass specialVehicle (10)
bus                  vehicleSubClass bus (6)
trailer              vehicleSubClass trailer (9)
motorcycle           vruSubClass motorcyclist: motorcycle (2)
bicycle              vruSubClass bicyclistAndLightVruVehicle: bicyclist (1)
pedestrian           vruSubClass pedestrian: ordinary-pedestrian (1)
barrier              otherSubClass singleObject (1)
traffic_cone         otherSubClass singleObject (1)
==================== ==========================================================

The CDD has no class for barriers or traffic cones, so both travel as a single "other" object; the
decoder tells them apart by footprint (a traffic cone's length and width are both at most
:data:`CONE_MAX_FOOTPRINT_M`). Decoding also accepts every other value a foreign station may send:
lightTruck -> truck, tram -> bus, agricultural -> construction_vehicle, unknown vehicle -> car,
any other VRU or a VRU group -> pedestrian, animal -> pedestrian, other subclasses -> barrier/cone.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.perception.detections import CLASS_NAMES

CONE_MAX_FOOTPRINT_M = 1.0

# TrafficParticipantType values allowed in vehicleSubClass:
# unknown | passengerCar..tram | agricultural
VEHICLE_SUBCLASS_VALUES = frozenset({0, 5, 6, 7, 8, 9, 10, 11, 14})

_ENCODE: dict[str, tuple[str, Any]] = {
    "car": ("vehicleSubClass", 5),
    "truck": ("vehicleSubClass", 8),
    "construction_vehicle": ("vehicleSubClass", 10),
    "bus": ("vehicleSubClass", 6),
    "trailer": ("vehicleSubClass", 9),
    "motorcycle": ("vruSubClass", ("motorcyclist", 2)),
    "bicycle": ("vruSubClass", ("bicyclistAndLightVruVehicle", 1)),
    "pedestrian": ("vruSubClass", ("pedestrian", 1)),
    "barrier": ("otherSubClass", 1),
    "traffic_cone": ("otherSubClass", 1),
}
OBJECT_CLASS_BY_LABEL: tuple[tuple[str, Any], ...] = tuple(_ENCODE[name] for name in CLASS_NAMES)

# The same as code arrays indexed by label: ObjectClass root index (0 vehicle, 1 VRU, 3 other),
# VruProfileAndSubprofile root index (VRU only) and the subclass value.
_CHOICE_INDEX = {"vehicleSubClass": 0, "vruSubClass": 1, "otherSubClass": 3}
_VRU_INDEX = {"pedestrian": 0, "bicyclistAndLightVruVehicle": 1, "motorcyclist": 2, "animal": 3}
CLASS_KIND_BY_LABEL = np.array([_CHOICE_INDEX[k] for k, _ in OBJECT_CLASS_BY_LABEL], dtype=np.int64)
CLASS_VRU_KIND_BY_LABEL = np.array(
    [_VRU_INDEX[x[0]] if k == "vruSubClass" else 0 for k, x in OBJECT_CLASS_BY_LABEL],
    dtype=np.int64,
)
CLASS_VALUE_BY_LABEL = np.array(
    [x[1] if k == "vruSubClass" else x for k, x in OBJECT_CLASS_BY_LABEL], dtype=np.int64
)

_VEHICLE_DECODE = {0: "car", 5: "car", 6: "bus", 7: "truck", 8: "truck", 9: "trailer"}
_VEHICLE_DECODE |= {10: "construction_vehicle", 11: "bus", 14: "construction_vehicle"}
_VRU_DECODE = {
    "pedestrian": "pedestrian",
    "bicyclistAndLightVruVehicle": "bicycle",
    "motorcyclist": "motorcycle",
    "animal": "pedestrian",
}


def label_of_object_class(object_class: Any, length_m: float, width_m: float) -> int | None:
    """nuScenes label index of a decoded ``ObjectClass`` CHOICE value; ``None`` if not mappable.

    ``length_m`` and ``width_m`` (NaN if unknown) separate traffic cones from barriers.
    """
    kind, value = object_class
    if kind == "vehicleSubClass":
        name = _VEHICLE_DECODE.get(value)
    elif kind == "vruSubClass":
        name = _VRU_DECODE.get(value[0])
    elif kind == "groupSubClass":
        name = "pedestrian"
    elif kind == "otherSubClass":
        cone = length_m <= CONE_MAX_FOOTPRINT_M and width_m <= CONE_MAX_FOOTPRINT_M
        name = "traffic_cone" if cone else "barrier"
    else:
        name = None
    return None if name is None else CLASS_NAMES.index(name)
