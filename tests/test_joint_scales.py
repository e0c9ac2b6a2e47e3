"""Per-joint sigma factors in calibration.json (`joint_scales`): stored, read back, validated."""

import dataclasses
import json

import numpy as np
import pytest

from imupose.core import configs
from imupose.core.errors import InputError
from imupose.inference import loading
from imupose.training import checkpoint

from helpers.models import write_untrained_model

TINY = configs.get_config("tiny")
TINY = dataclasses.replace(TINY, model=dataclasses.replace(TINY.model, dense=8, hidden=4))


def test_joint_scales_round_trip_and_removal(tmp_path):
    d = write_untrained_model(tmp_path, TINY)
    g = np.linspace(0.6, 2.4, 15)
    checkpoint.save_sigma_scale(d, 1.3, joint_scales=g)
    m = loading.load_model(d)
    assert m.meta["sigma_scale"] == 1.3
    np.testing.assert_allclose(m.meta["joint_scales"], g)
    checkpoint.save_sigma_scale(d, 1.1)  # a new scale without factors drops the old ones
    assert loading.load_model(d).meta["joint_scales"] is None


@pytest.mark.parametrize("bad", [[1.0] * 14, [1.0] * 14 + [0.0], [1.0] * 14 + [1e9], "x", [True] * 15,
                                 [1.0] * 14 + [10**400]])
def test_bad_joint_scales_are_refused(tmp_path, bad):
    d = write_untrained_model(tmp_path, TINY)
    (d / "calibration.json").write_text(json.dumps({"sigma_scale": 1.0, "joint_scales": bad}) if bad != [1.0] * 14
                                        + [10**400] else '{"sigma_scale": 1.0, "joint_scales": [' + "1.0, " * 14
                                        + "1" + "0" * 400 + "]}")
    with pytest.raises(InputError, match="joint_scales must be 15 numbers"):
        loading.load_model(d)
