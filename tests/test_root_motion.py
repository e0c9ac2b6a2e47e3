"""Root translation from the pose (imupose.geometry.root_motion) and the AMASS/BVH outputs of `predict`."""

import numpy as np
import pytest

from imupose.apps import predict
from imupose.geometry import rotations, root_motion, skeleton
from imupose.io import amass, mocap
from imupose.simulation import synth


def _lowest_foot(rot, trans):
    rel = root_motion.joint_positions(rot)
    feet = [j for leg in root_motion.FOOT_POINTS for j in leg]
    return skeleton.OFFSETS[0, 1] + trans[:, 1] + rel[:, feet, 1].min(axis=1)


def test_walk_moves_forward_with_the_truth_on_the_floor():
    m = synth.generate(0, "walk", 4.0, 60.0)
    est = root_motion.root_translation(m.rot, m.fps)
    assert est.shape == (m.num_frames, 3) and est.dtype == np.float32
    np.testing.assert_allclose(est[0, [0, 2]], 0.0)
    np.testing.assert_allclose(_lowest_foot(m.rot, est), 0.0, atol=1e-5)
    d_est, d_true = est[-1, [0, 2]] - est[0, [0, 2]], m.trans[-1, [0, 2]] - m.trans[0, [0, 2]]
    cos = d_est @ d_true / np.linalg.norm(d_est) / np.linalg.norm(d_true)
    assert cos > 0.97, cos
    assert 0.7 < np.linalg.norm(d_est) / np.linalg.norm(d_true) < 1.4


def test_standing_still_does_not_drift():
    m = synth.generate(0, "wave", 3.0, 60.0)  # arms move, feet planted
    rot = np.array(m.rot)
    rot[:, [1, 2, 4, 5, 7, 8, 10, 11]] = np.eye(3, dtype=np.float32)  # legs straight
    est = root_motion.root_translation(rot, m.fps)
    assert np.abs(est[:, [0, 2]]).max() < 0.02


def test_support_foot_hands_over_during_a_walk():
    m = synth.generate(1, "walk", 4.0, 60.0)
    sup = root_motion.support_foot(root_motion.joint_positions(m.rot), m.fps)
    assert set(sup.tolist()) == {0, 1}
    assert 4 <= np.count_nonzero(np.diff(sup)) <= 20  # about one hand-over per step, no flicker


def test_rejects_a_bad_shape():
    with pytest.raises(ValueError):
        root_motion.root_translation(np.zeros((5, 15, 3, 3)), 60.0)


def _prediction(T=90, seed=0):
    m = synth.generate(seed, "walk", T / 60.0, 60.0)
    pose = np.array(rotations.so3_log(m.rot), np.float32)
    root = pose[:, 0].copy()
    pose[:, 0] = 0.0
    z15 = np.full((T, 15, 3), 0.1, np.float32)
    pred = predict.PosePrediction(pose, z15, z15, z15, np.ones(T, np.float32), root, np.ones(T, np.float32), 60.0)
    return pred._replace(trans=predict.prediction_trans(pred))


def test_amass_layout_round_trips_through_the_amass_reader(tmp_path):
    pred = _prediction()
    out = predict.write_prediction(pred, tmp_path / "x.npz")
    with np.load(out) as z:
        assert z["poses"].shape == (90, 72) and z["trans"].shape == (90, 3)
        assert z["betas"].shape == (10,) and not z["betas"].any()
        assert str(z["gender"]) == "neutral" and float(z["mocap_framerate"]) == 60.0
        assert "sigma" in z.files and "pose" in z.files  # today's keys stay
        # AMASS is Z up (pelvis at J0 + trans, Z-up world): the pelvis height is the Y-up one
        j0 = skeleton.OFFSETS[0]
        assert abs((j0[2] + z["trans"][0, 2]) - (j0[1] + pred.trans[0, 1])) < 1e-5
    m = amass.read_amass(out)
    assert m.fps == 60.0
    np.testing.assert_allclose(m.rot, predict.global_pose(pred), atol=2e-5)
    np.testing.assert_allclose(m.trans, pred.trans, atol=2e-5)
    np.testing.assert_allclose(_lowest_foot(m.rot, m.trans)[0], 0.0, atol=1e-4)


def test_bvh_output_stands_on_the_floor_and_walks(tmp_path):
    pred = _prediction()
    out = predict.write_prediction(pred, tmp_path / "x.bvh")
    m = mocap.read_motion(out, skeleton="smpl")
    np.testing.assert_allclose(_lowest_foot(m.rot, m.trans)[0], 0.0, atol=2e-3)
    assert np.linalg.norm(m.trans[-1, [0, 2]] - m.trans[0, [0, 2]]) > 0.5  # the root moves


def test_json_output_has_the_amass_keys(tmp_path):
    import json

    pred = _prediction(T=30)
    obj = json.loads(predict.write_prediction(pred, tmp_path / "x.json").read_text())
    assert np.asarray(obj["poses"]).shape == (30, 72) and obj["gender"] == "neutral"
    assert np.asarray(obj["trans"]).shape == (30, 3) and obj["mocap_framerate"] == 60.0


def test_root_motion_experiment_on_a_small_bank(content_bank, tmp_path):
    import importlib.util
    import json
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "root_motion.py"
    spec = importlib.util.spec_from_file_location("experiments_root_motion", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(["--bank", str(content_bank), "--workdir", str(tmp_path), "--checkpoint", ""])
    res = json.loads((tmp_path / "results.json").read_text())
    alls = res["truth_pose"]["all"]  # the test split's walk and run clips
    assert alls["clips"] >= 1 and 0 <= alls["raw_drift_per_10m"] < 10 and 0.3 < alls["raw_path_ratio"] < 2
    assert "predicted_pose" not in res and "| truth pose | all |" in (tmp_path / "table.md").read_text()


def test_view_truth_from_a_bank_clip(content_bank):
    from imupose.apps import view
    from imupose.core.errors import InputError

    by_index = view.load_truth(content_bank, "0")
    assert by_index.sigma_deg is None and by_index.pos.shape[1:] == (24, 3)
    by_name = view.load_truth(content_bank, "run_x")
    assert "run_x" in by_name.name
    with pytest.raises(InputError):
        view.load_truth(content_bank, "no-such-clip")
    with pytest.raises(InputError):
        view.load_truth(content_bank, "999")


def _jittered(rot, deg: float, seed: int = 0) -> np.ndarray:
    """Local rotations with a random rotation of about `deg` degrees per joint and frame (a predicted pose's jitter)."""
    from imupose.geometry import rotations as rot_lib

    rng = np.random.default_rng(seed)
    noise = np.asarray(rot_lib.so3_exp(np.radians(deg) * rng.normal(size=rot.shape[:2] + (3,)).astype(np.float32)))
    out = np.asarray(rot, np.float64) @ noise.astype(np.float64)
    out[:, 0] = rot[:, 0]
    return out


def _path(trans) -> tuple[float, float]:
    h = np.asarray(trans, np.float64)[:, [0, 2]]
    return float(np.sum(np.linalg.norm(np.diff(h, axis=0), axis=1))), float(np.linalg.norm(h[-1] - h[0]))


@pytest.mark.parametrize("kind", ["wave", "raise"])
def test_a_standing_person_stays_put_despite_pose_jitter(kind):
    from imupose.simulation import synth

    m = synth.generate(5, kind, 8.0, 30.0)
    rot = _jittered(m.rot, 2.0)
    still = root_motion.standing(root_motion.joint_positions(rot), m.fps)
    assert still.mean() > 0.8, still.mean()
    free, _ = _path(root_motion.root_translation(rot, m.fps, hold_standing=False))
    held, net = _path(root_motion.root_translation(rot, m.fps))
    assert free > 0.5, free  # without the standing state the jitter walks the pelvis around
    assert held < 0.15 * free and net < 0.1, (held, free, net)


def test_standing_is_not_found_in_a_walk_so_its_path_is_unchanged():
    from imupose.simulation import synth

    m = synth.generate(2, "walk", 8.0, 30.0)
    rot = _jittered(m.rot, 2.0)
    assert root_motion.standing(root_motion.joint_positions(rot), m.fps).mean() < 0.05
    a = root_motion.root_translation(rot, m.fps, hold_standing=False)
    b = root_motion.root_translation(rot, m.fps)
    assert _path(b)[1] > 3.0 and _path(b)[0] == pytest.approx(_path(a)[0], rel=0.05)
