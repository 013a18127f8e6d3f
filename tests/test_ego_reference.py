"""The contract's ego point: box centres moved to the rear axle by hand-computed answers, the offsets' sources,
and datasets made with another point refused by name."""

import json
import math

import numpy as np
import pytest

from redlight.data.ego_reference import (
    EgoReferenceError,
    centre_to_rear_axle,
    check_ego_reference,
    rear_axle_offset,
    record,
)
from redlight.data.shards import MANIFEST, read_manifest
from redlight.data.synthetic.generate import generate_dataset


def test_the_rear_axle_is_the_offset_back_along_the_heading():
    centre = np.array([[10.0, 5.0], [0.0, 0.0]])
    heading = np.array([0.0, math.pi / 2])
    rear = centre_to_rear_axle(centre, heading, 1.5)
    np.testing.assert_allclose(rear, [[8.5, 5.0], [0.0, -1.5]], atol=1e-12)


def test_offsets_come_from_py123ds_vehicles_or_the_user():
    assert rear_axle_offset("waymo", None, "a.pkl") == 1.461  # py123d's wod-motion Chrysler Pacifica
    assert rear_axle_offset("nuscenes", None, "a.pkl") == 1.385  # its Renault Zoe
    assert rear_axle_offset("waymo", 1.2, "a.pkl") == 1.2  # --rear-axle-offset wins
    with pytest.raises(EgoReferenceError, match=r"b\.pkl: metadata\.dataset 'lyft' .*--rear-axle-offset"):
        rear_axle_offset("lyft", None, "b.pkl")


def _rewrite(root, generator_update):
    manifest = json.loads((root / MANIFEST).read_text())
    manifest["generator"].update(generator_update)
    (root / MANIFEST).write_text(json.dumps(manifest))


def test_a_dataset_made_with_another_point_is_refused_by_name(tmp_path):
    root = generate_dataset(tmp_path / "w", sequences=4, seed=0, workers=1, progress=False)
    assert read_manifest(root)["generator"]["ego_reference"] == record("rear_axle")
    _rewrite(root, {"ego_reference": {"point": "box_centre"}})
    with pytest.raises(EgoReferenceError, match=r"generator\.ego_reference\.point is 'box_centre'.*'rear_axle'"):
        read_manifest(root)
    # A ScenarioNet dataset from before the record was box-centred: refused too.
    manifest = json.loads((root / MANIFEST).read_text())
    del manifest["generator"]["ego_reference"]
    manifest["generator"]["name"] = "redlight.scenarionet"
    with pytest.raises(EgoReferenceError, match="reconvert"):
        check_ego_reference(manifest, "old/manifest.json")
    manifest["generator"]["name"] = "redlight.synthetic"  # the world always simulated the rear axle
    check_ego_reference(manifest, "old/manifest.json")
