import numpy as np
import pytest

from redlight.data.schema import SampleError, collate, validate_sample
from redlight.data.synthetic.generate import make_samples
from redlight.data.synthetic.world import WorldConfig


@pytest.fixture(scope="module")
def sample():
    return make_samples(0, 0, WorldConfig(image_height=32, image_width=64))[0]


def broken(sample, **changes):
    s = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in sample.items()}
    for k, v in changes.items():
        if v is None:
            s.pop(k)
        else:
            s[k] = v
    return s


def test_generated_samples_pass(sample):
    assert validate_sample(sample) is sample


@pytest.mark.parametrize("field, value, message", [
    ("future_delta", np.zeros((49, 2), np.float32), "shape"),
    ("future_delta", np.zeros((50, 2), np.float64), "dtype"),
    ("ego_history", np.full((16, 4), np.nan, np.float32), "NaN or inf"),
    ("stop_line_rho", np.float32(np.inf), "NaN or inf"),
    ("future_mask", np.array([True] * 10 + [False] + [True] * 39), "holes"),
    ("tl_state", np.int64(3), "out of range"),
    ("stop_line_sincos", np.array([0.5, 0.5], np.float32), "unit vector"),
    ("v0", np.float32(42.0), "ego_history"),
    ("goal", None, "missing"),
])
def test_bad_samples_name_the_sample_and_field(sample, field, value, message):
    with pytest.raises(SampleError, match=message) as err:
        validate_sample(broken(sample, **{field: value}))
    assert sample["sample_id"] in str(err.value) and f"'{field}'" in str(err.value)


def test_collate_keeps_ids_and_drops_images_unless_all_have_them(sample):
    other = broken(sample, images=None, sample_id="x")
    batch = collate([sample, other])
    assert batch["sample_id"] == [sample["sample_id"], "x"]
    assert "images" not in batch and batch["future_delta"].shape == (2, 50, 2)
    assert collate([sample, sample])["images"].shape == (2, 5, 3, 32, 64)


def test_make_sample_casts_to_the_contract_and_derives_v0():
    from redlight.data.schema import make_sample

    hist = np.zeros((16, 4))
    hist[-1, :2] = [3.0, 4.0]
    s = make_sample("a", "seq", ego_history=hist, future_delta=np.zeros((50, 2)), future_mask=np.ones(50, int),
                    route=np.zeros((20, 2)), goal=[1, 2], tl_state=2, tl_any_raw=1, tl_ego_relevant_raw=0,
                    stop_line_present=False, stop_line_rho=3, stop_line_sincos=[0, 1])
    assert s["v0"] == np.float32(5.0) and s["ego_history"].dtype == np.float32 and s["future_mask"].dtype == bool
    validate_sample(s)
    with pytest.raises(KeyError, match="speed"):
        make_sample("a", "seq", ego_history=hist, speed=1.0)


def test_amber_without_a_red_light_is_refused(sample):
    assert "tl_amber" in sample  # every synthetic sample states the phase (world v5)
    for tl in (0, 1):
        with pytest.raises(SampleError, match="amber is a red state") as err:
            validate_sample(broken(sample, tl_state=np.int64(tl), tl_amber=np.bool_(True)))
        assert sample["sample_id"] in str(err.value) and "'tl_amber'" in str(err.value)
    assert validate_sample(broken(sample, tl_state=np.int64(2), tl_amber=np.bool_(True)))
