"""The contract's ego reference point: the rear axle, for every source.

Every ego-frame field of a sample (history, future, route, goal, stop-line distance) is measured from one point
of the vehicle. The contract names the centre of the rear axle, because it is the point nuPlan, NAVSIM and py123d
log, and the point a kinematic bicycle model (the closed loop's tracker) steers: its velocity points along the
heading, so a vehicle driving a curve has no sideslip there. The synthetic world simulates that point.

A source that logs another point is converted with the vehicle's own geometry: ScenarioNet's ego state is the
bounding-box centre, and the rear axle lies ``rear_axle_behind_centre_m`` behind it along the heading. ScenarioNet
carries the box but no wheelbase, so the offset is py123d's vehicle parameter for the dataset's ego vehicle
(``VEHICLE_OFFSETS``), or the one a user gives (``--rear-axle-offset``). The manifest records the point and the
offsets used (``generator.ego_reference``), and ``check_ego_reference`` refuses a dataset made with another point.
"""

from __future__ import annotations

import numpy as np

from redlight.errors import ConfigError

REFERENCE_POINT = "rear_axle"
"""The contract's ego point: the centre of the rear axle, on the ground."""

VEHICLE_OFFSETS: dict[str, tuple[str, float]] = {
    "waymo": ("wod-motion_chrysler_pacifica", 1.461),
    "womd": ("wod-motion_chrysler_pacifica", 1.461),
    "nuplan": ("nuplan_chrysler_pacifica", 1.461),
    "nuscenes": ("nuscenes_renault_zoe", 1.385),
    "av2": ("av2_ford_fusion_hybrid", 1.339),
    "argoverse2": ("av2_ford_fusion_hybrid", 1.339),
}
"""ScenarioNet ``metadata.dataset`` -> (ego vehicle, metres from its rear axle forward to its box centre): py123d
0.7's vehicle parameters (``EgoStateSE3Metadata.rear_axle_to_center_longitudinal`` of each parser), so a scene
converted through ScenarioNet and through py123d lands on the same point."""


class EgoReferenceError(ConfigError):
    """A dataset or a source whose ego point is not the contract's, or cannot be converted to it."""


def rear_axle_offset(dataset: str, override: float | None, source: str) -> float:
    """Metres from the rear axle forward to the box centre for a ScenarioNet ``dataset``'s ego vehicle.

    Raises:
        EgoReferenceError: naming ``metadata.dataset`` and the file, for a dataset without known parameters
            and no ``override``.
    """
    if override is not None:
        return float(override)
    if dataset.lower() not in VEHICLE_OFFSETS:
        raise EgoReferenceError(
            f"{source}: metadata.dataset {dataset!r} has no known ego vehicle, so its box centre cannot be moved to "
            f"the rear axle (known: {', '.join(sorted(VEHICLE_OFFSETS))}); pass --rear-axle-offset METRES (rear "
            "axle to box centre, along the heading)")
    return VEHICLE_OFFSETS[dataset.lower()][1]


def centre_to_rear_axle(pos: np.ndarray, heading: np.ndarray, offset: float) -> np.ndarray:
    """Rear-axle positions (T, 2) m from box-centre positions ``pos`` (T, 2) m and headings (T,) rad: ``offset``
    metres back along the heading."""
    heading = np.asarray(heading, dtype=np.float64)
    return np.asarray(pos, dtype=np.float64) - offset * np.stack([np.cos(heading), np.sin(heading)], axis=-1)


def record(source_point: str, offsets: dict[str, float] | None = None) -> dict:
    """The manifest's ``generator.ego_reference``: the contract's point, the point the source logs, and the
    offsets (m, per dataset) used to move from one to the other."""
    return {"point": REFERENCE_POINT, "source_point": source_point,
            "rear_axle_behind_centre_m": dict(sorted((offsets or {}).items()))}


LEGACY_POINTS = {"redlight.scenarionet": "box_centre"}
"""Generators whose datasets predate the record, by the point they used: ScenarioNet's were box-centred; the
world and py123d logs were on the rear axle already."""


def check_ego_reference(manifest: dict, source: str) -> None:
    """Refuse a dataset whose samples are not measured from the contract's ego point.

    Raises:
        EgoReferenceError: naming ``generator.ego_reference.point`` and the manifest.
    """
    generator = manifest.get("generator") or {}
    recorded = generator.get("ego_reference")
    point = recorded.get("point") if isinstance(recorded, dict) else LEGACY_POINTS.get(generator.get("name"))
    if point is not None and point != REFERENCE_POINT:
        raise EgoReferenceError(
            f"{source}: generator.ego_reference.point is {point!r}, but the sample contract measures every ego-frame "
            f"field from the {REFERENCE_POINT!r} (stop lines would be off by the distance between the two); "
            "reconvert the logs with this version of redlight")
