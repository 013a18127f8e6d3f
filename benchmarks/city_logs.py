"""Synthetic-world logs that share one city-sized 123D map, for measuring conversion at a city's scale.

How the city is built: ``logs`` world sequences are exported as 123D logs (py123d's writers, the export verb's
code), each sequence's road moved to a tile of its own 5 km apart so that none overlaps another. Their roads
(lanes, cross and side lanes, stop zones, ids shifted per tile) go into one dataset-level map, as nuPlan's four
cities are shared by thousands of logs, and filler streets make up the rest of the city's ``lanes``: rows of
60 m lanes chained end to end, a traffic-light stop zone at the start of every fifth, laid out south of the
tiles. The logs are the same whatever the city's size; only the map around them grows.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

TILE_M = 5000.0
"""The tiles' spacing (m): a world road is at most a few km long."""
ID_STRIDE = 10_000
"""Each tile's map ids start at a multiple of this (a world road uses ids below 7,000)."""
FILLER_ID = 10_000_000
FILLER_LANE_M, FILLER_ROW_M, FILLER_PER_ROW = 60.0, 12.0, 100


def tile(seq, k: int):
    """Sequence ``seq`` with its road moved ``k`` tiles east (a copy)."""
    moved = copy.deepcopy(seq)
    moved.road.xy = moved.road.xy + np.array([k * TILE_M, 0.0])
    return moved


def filler(count: int, speed: float = 13.0) -> list:
    """``count`` filler lanes in rows south of the tiles, chained east within a row, with a stop zone at the start
    of every fifth (py123d map objects)."""
    from py123d.datatypes.map_objects.map_layer_types import StopZoneType

    from redlight.data.synthetic.export_123d import _lane, _stop_zone

    objects = []
    for i in range(count):
        row, col = divmod(i, FILLER_PER_ROW)
        x0, y = col * FILLER_LANE_M, -2000.0 - row * FILLER_ROW_M
        centre = np.stack([np.linspace(x0, x0 + FILLER_LANE_M, 13), np.full(13, y)], axis=1)
        last = col + 1 == FILLER_PER_ROW or i + 1 == count
        objects.append(_lane(FILLER_ID + i, centre, [] if last else [FILLER_ID + i + 1],
                             [FILLER_ID + i - 1] if col else [], speed))
        if i % 5 == 0:
            edge = np.array([[x0, y + 1.75], [x0, y - 1.75]])
            objects.append(_stop_zone(FILLER_ID + 5_000_000 + i, edge, np.array([1.0, 0.0]), FILLER_ID + i,
                                      StopZoneType.TRAFFIC_LIGHT))
    return objects


def write_city(root: Path, lanes: int, logs: int, seed: int = 0, split: str = "redlight_city") -> Path:
    """``logs`` world sequences as camera-less 123D logs under ``root`` sharing one map of ``lanes`` lanes (their
    own roads plus filler). Returns ``root`` (a 123D data root: ``logs/`` and ``maps/``)."""
    from py123d.datatypes.map_objects.map_objects import Lane

    from redlight.data.synthetic.export_123d import export_sequence, map_objects, write_city_map
    from redlight.data.synthetic.world import WorldConfig, simulate_sequence

    config = WorldConfig(render_images=False)
    seqs = [tile(simulate_sequence(seed, k, config), k) for k in range(logs)]
    objects = [obj for k, seq in enumerate(seqs) for obj in map_objects(seq, config, k * ID_STRIDE)]
    own = sum(isinstance(obj, Lane) for obj in objects)
    if lanes < own:
        raise ValueError(f"a city of {lanes} lanes cannot hold the {logs} logs' own {own} lanes")
    meta = write_city_map(root, f"city-{lanes}", split, objects + filler(lanes - own))
    for k, seq in enumerate(seqs):
        export_sequence(seq, root, f"city-{seed}-{k:04d}", split, config, images=False, id_base=k * ID_STRIDE,
                        map_metadata=meta)
    return root
