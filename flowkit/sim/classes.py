"""Argoverse 2 category names, in the order the real labels index them."""
from __future__ import annotations

# The 30 AV2 Sensor categories, alphabetical: label index i means CLASS_NAMES[i],
# -1 means background (ground, buildings, poles, vegetation).
CLASS_NAMES: tuple = (
    "ANIMAL", "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS",
    "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "OFFICIAL_SIGNALER",
    "PEDESTRIAN", "RAILED_VEHICLE", "REGULAR_VEHICLE", "SCHOOL_BUS", "SIGN", "STOP_SIGN",
    "STROLLER", "TRAFFIC_LIGHT_TRAILER", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "WHEELCHAIR",
    "WHEELED_DEVICE", "WHEELED_RIDER",
)

BACKGROUND = -1


def class_index(name: str) -> int:
    """Index of an AV2 category name in :data:`CLASS_NAMES`."""
    try:
        return CLASS_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown class name {name!r}; expected one of the 30 AV2 categories") from None
