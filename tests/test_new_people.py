"""Calibration for a new person (imupose.evaluation.new_people): the fit, per-joint factors and leave-one-person-out."""

import numpy as np
import pytest

from imupose.evaluation import new_people


def _person(rng, n, err_scale, joint_boost=None):
    sigma = rng.uniform(0.01, 0.03, size=(n, 45))
    scale = np.full(45, err_scale) if joint_boost is None else np.repeat(joint_boost, 3) * err_scale
    err = rng.normal(size=(n, 45)) * sigma * scale
    return err, sigma, rng.uniform(0.5, 3.0, size=n)


def test_person_of():
    assert new_people.person_of("/d/ds3.tar.xz:cmu-subsets/subjects60_61_salsa/61_11_scaled.bvh") == "cmu-61"
    assert new_people.person_of("/d/ds3.tar.xz:cmu-subsets/subject69_walk_turn/69_01_1.bvh") == "cmu-69"
    assert new_people.person_of("/d/lab_a/take.bvh") == "lab_a"


def test_per_joint_factors_reach_nominal_coverage_on_every_joint():
    rng = np.random.default_rng(0)
    boost = np.linspace(1.0, 4.0, 15)  # joints whose error is mostly posture: far wider than their sigma says
    err, sigma, d = _person(rng, 4000, 2.0, boost)
    one = new_people.scores(err, new_people.apply(new_people.fit(err, sigma, d, per_joint=False), sigma, d))
    per = new_people.scores(err, new_people.apply(new_people.fit(err, sigma, d, per_joint=True), sigma, d))
    assert one["coverage_1sigma"] == pytest.approx(0.6827, abs=0.01)
    assert one["worst_joint_coverage"] < 0.45  # one scale over-covers easy joints and under-covers hard ones
    assert all(abs(v - 0.6827) < 0.03 for v in per["coverage_1sigma_per_joint"].values())


def test_cross_fit_scores_each_person_with_the_others_calibration():
    rng = np.random.default_rng(1)
    people = {"a": _person(rng, 2000, 2.0), "b": _person(rng, 2000, 2.0), "c": _person(rng, 2000, 4.0)}
    out = new_people.cross_fit(people, per_joint=False, alpha=0.0)
    # a and b are fitted on a person like them plus the wider c: they over-cover; c, fitted on a and b, under-covers
    assert out["per_person"]["c"]["coverage_1sigma"] < 0.5 < 0.68 < out["per_person"]["a"]["coverage_1sigma"]
    assert out["pooled"]["frames"] == 6000
    assert out["per_person"]["c"]["calibration"]["scale"] == pytest.approx(
        new_people.fit(*(np.concatenate([people[p][i] for p in "ab"]) for i in range(3)), per_joint=False,
                       alpha=0.0)["scale"])
    with pytest.raises(ValueError, match="two people"):
        new_people.cross_fit({"a": people["a"]})
