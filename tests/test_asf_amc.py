"""ASF/AMC (io/asf_amc.py): parsing, retargeting of the CMU sample, BVH round trip, folders/archives, bank, view."""

import io
import json
import shutil
import tarfile

import numpy as np
import pytest

from imupose.core import errors, smpl
from imupose.geometry import rotations_np
from imupose.io import archives, asf_amc, bvh, mocap, retarget, skeleton_detect

J = smpl.JOINT_INDEX

_ASF = """# a tiny skeleton: root, a two-bone leg pair, a spine with two arms and a head
:version 1.10
:name test
:units
  mass 1.0
  length 0.45
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name lfemur
     direction 0 -1 0
     length 7
     axis 0 0 20 XYZ
    dof rx ry rz
  end
  begin
     id 2
     name ltibia
     direction 0 -1 0
     length 7
     axis 0 0 20 XYZ
    dof rx
  end
:hierarchy
  begin
    root lfemur
    lfemur ltibia
  end
"""


def _amc(frames, radians=False):
    lines = [":FULLY-SPECIFIED", ":RADIANS" if radians else ":DEGREES"]
    for i, (root, fem, tib) in enumerate(frames, 1):
        lines += [str(i), "root " + " ".join(map(str, root)), "lfemur " + " ".join(map(str, fem)),
                  "ltibia " + " ".join(map(str, tib))]
    return "\n".join(lines) + "\n"


def test_bone_frames_axis_and_units():
    """A bone with `axis 0 0 20`: its AMC rx turns about the bone frame's x (the world x turned 20 deg about z)."""
    amc = _amc([((1, 2, 3, 0, 0, 0), (0, 0, 0), (0,)), ((1, 2, 3, 0, 0, 0), (0, 0, 0), (90,))])
    d = asf_amc.parse_asf_amc(_ASF, amc, name="t.amc", asf_name="t.asf")
    assert d.skeleton.names == ("root", "lfemur", "ltibia") and d.num_frames == 2 and d.fps == asf_amc.AMC_FPS
    G, P = retarget._fk(d.local_rotations(), d.translations(), d.skeleton.parents)
    cm = 2.54 / 0.45
    np.testing.assert_allclose(P[:, 0], [[cm, 2 * cm, 3 * cm]] * 2, atol=1e-9)  # root position in cm
    np.testing.assert_allclose(P[0, 2] - P[0, 1], [0, -7 * cm, 0], atol=1e-9)  # knee 7 units below the hip
    # frame 1: the tibia turned 90 deg about its axis-frame x = Rz(20) x: the ankle end swings to +-z
    end = P[1, 2] + G[1, 2] @ d.skeleton.end_sites[2]
    shin = (end - P[1, 2]) / (7 * cm)
    x20 = np.array([np.cos(np.deg2rad(20)), np.sin(np.deg2rad(20)), 0.0])
    R = rotations_np.axis_angle_to_matrix(x20 * np.pi / 2)
    np.testing.assert_allclose(shin, R @ [0, -1, 0], atol=1e-9)
    # radians give the same
    amc_r = _amc([((1, 2, 3, 0, 0, 0), (0, 0, 0), (0,)), ((1, 2, 3, 0, 0, 0), (0, 0, 0), (np.pi / 2,))], True)
    d2 = asf_amc.parse_asf_amc(_ASF, amc_r)
    np.testing.assert_allclose(d2.local_rotations(), d.local_rotations(), atol=1e-9)


@pytest.mark.parametrize("bad, match", [
    (lambda a, m: (a, m.replace("ltibia 0", "lradius 0")), "lradius.*not in the ASF"),
    (lambda a, m: (a, m.replace("ltibia 0\n", "ltibia 0 5\n")), "has 2 values"),
    (lambda a, m: (a.replace("axis 0 0 20 XYZ", "axis 0 0 20 XXZ", 1), m), "axis order"),
    (lambda a, m: (a.replace("root lfemur", "root lfemur rfoot"), m), "unknown bone 'rfoot'"),
    (lambda a, m: (a, ":DEGREES\n"), "zero-length"),
    (lambda a, m: (a.replace("length 7", "length x", 1), m), "expected numbers"),
])
def test_malformed_inputs_name_the_problem(bad, match):
    asf, amc = bad(_ASF, _amc([((0, 0, 0, 0, 0, 0), (0, 0, 0), (0,))]))
    with pytest.raises(errors.InputError, match=match):
        asf_amc.parse_asf_amc(asf, amc, name="t.amc", asf_name="t.asf")


def test_asf_lookup_rules(tmp_path):
    assert asf_amc.asf_candidates("a/11_01.amc", ["a/11.asf", "a/12.asf", "b/11.asf"]) == "a/11.asf"
    assert asf_amc.asf_candidates("a/11_01.amc", ["a/skel.asf"]) == "a/skel.asf"  # the only one beside it
    assert asf_amc.asf_candidates("a/11_01.amc", ["a/12.asf", "a/13.asf"]) is None
    (tmp_path / "7_01.amc").write_text(_amc([((0, 0, 0, 0, 0, 0), (0, 0, 0), (0,))]))
    with pytest.raises(errors.InputError, match=r"put 7\.asf beside it"):
        asf_amc.asf_for(str(tmp_path / "7_01.amc"))


def _sample(shared_data):
    d = shared_data / "cmu-asf-amc"
    if not (d / "11.asf").is_file():
        pytest.skip(f"{d}/11.asf not found")
    return d


def _rotvec_deg(R):
    from scipy.spatial.transform import Rotation

    return np.rad2deg(Rotation.from_matrix(np.asarray(R, np.float64)).as_rotvec())


def test_cmu_sample_retargets_plausibly(shared_data):
    """11_01 (597 frames, 120 fps), detected by structure; numbers pinned after looking at it (stick figures of the
    source and SMPL side by side): knees bend about +x only, elbows about y with the anatomical signs."""
    d = asf_amc.read_asf_amc(_sample(shared_data) / "11_01.amc")
    assert d.num_frames == 597 and d.fps == 120.0
    det = skeleton_detect.detect(d)
    assert det.method == "structure" and det.up_axis == "+Y" and det.unit_name == "cm"
    assert det.joint_map.joints["left_knee"] == "ltibia" and det.joint_map.joints["spine3"] == "thorax"
    assert det.joint_map.joints["neck"] == "lowerneck" and det.joint_map.joints["left_collar"] == "lclavicle"
    rot, trans = retarget.retarget(d, det.joint_map)
    for knee in ("left_knee", "right_knee"):
        rv = _rotvec_deg(rot[:, J[knee]])
        assert 75 < rv[:, 0].max() < 100 and rv[:, 0].min() > -1 and np.abs(rv[:, 1:]).max() < 0.1
    for elbow, sign in (("left_elbow", -1), ("right_elbow", 1)):
        rv = _rotvec_deg(rot[:, J[elbow]])
        flex = sign * rv[:, 1]
        assert flex.min() > 5 and flex.max() > 80 and np.abs(rv[:, [0, 2]]).max() < 0.1
    assert rot[:, 0, 1, 1].min() > np.cos(np.deg2rad(40))  # the pelvis stays upright
    pelvis_y = trans[:, 1] + smpl.OFFSETS[0, 1]
    assert 0.85 < np.median(pelvis_y) < 1.05  # CMU units -> metres: the pelvis about 1 m above the floor
    res = mocap.retarget_check.check(d, det.joint_map, rot)
    assert res.ok and all(c is not None and c > 0.99 for c in res.hinges.values())


def test_bvh_written_from_asf_amc_reads_back_the_same(shared_data, tmp_path):
    d = asf_amc.read_asf_amc(_sample(shared_data) / "11_01.amc")
    rot, trans = retarget.retarget(d, skeleton_detect.resolve("auto", d))
    p = tmp_path / "11_01.bvh"
    p.write_text(bvh.format_bvh(d, precision=8))
    m = mocap.read_motion(p)
    assert m.fps == 120.0 and m.num_frames == 597
    R = np.swapaxes(m.rot.astype(np.float64), -1, -2) @ rot.astype(np.float64)
    q = rotations_np.matrix_to_quat(R)
    assert (2 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), q[..., 0])).max() < 1e-4
    np.testing.assert_allclose(m.trans, trans, atol=1e-5)


def _tar(path, members):
    with tarfile.open(path, "w:xz") as tf:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))


def test_archive_pairs_amc_with_its_asf_in_any_order(shared_data, tmp_path):
    s = _sample(shared_data)
    asf, amc = (s / "11.asf").read_bytes(), (s / "11_01.amc").read_bytes()
    _tar(tmp_path / "a.tar.xz", [("cmu/11_01.amc", amc), ("cmu/11.asf", asf), ("other/12_01.amc", amc)])
    got = list(archives.iter_members([tmp_path / "a.tar.xz"]))
    members = [g for g in got if isinstance(g, archives.Member)]
    skipped = [g for g in got if isinstance(g, archives.Skipped)]
    assert [m.name.split(":")[-1] for m in members] == ["cmu/11_01.amc"]
    assert members[0].companion[0].endswith("cmu/11.asf") and members[0].companion[1] == asf
    assert len(skipped) == 1 and "12.asf" in skipped[0].reason
    # on disk: the AMC finds its ASF beside it
    (tmp_path / "disk").mkdir()
    shutil.copy(s / "11.asf", tmp_path / "disk/11.asf")
    shutil.copy(s / "11_01.amc", tmp_path / "disk/11_01.amc")
    [m] = list(archives.iter_members([tmp_path / "disk"]))
    assert m.kind == "amc" and m.companion[0] == str(tmp_path / "disk/11.asf")


@pytest.mark.slow
def test_asf_amc_sample_prepares_and_views(shared_data, tmp_path):
    from imupose.apps import view
    from imupose.data import bank

    s = _sample(shared_data)
    summary = bank.prepare([s], tmp_path / "bank", fps=30, workers=1, progress=False)
    assert summary["sequences"] == 1 and not summary["skipped"]
    b = bank.Bank(tmp_path / "bank")
    seq = b.meta["sequences"][0]
    assert seq["skeleton"] == "detected" and seq["source_fps"] == 120.0 and seq["retarget_check"]["ok"]
    assert b.meta["retarget_check"]["checked"] == 1 and not b.meta["retarget_check"]["failed_skipped"]
    assert b.motion(0).num_frames == 150  # 597 frames at 120 fps -> 30 fps
    clip = view.load_clip(s / "11_01.amc")
    assert clip.pos.shape == (597, 24, 3) and np.all(np.isfinite(clip.pos))
    truth = view.load_truth(s / "11_01.amc")
    assert truth.sigma_deg is None and truth.fps == 120.0
    json.dumps(b.meta)  # meta.json stays plain JSON


@pytest.mark.slow
def test_viewer_builds_the_amc_scene_with_a_bvh_truth(shared_data, tmp_path):
    """`imupose view 11_01.amc --truth 11_01.bvh`, headless: the scene is built and frames render (no browser)."""
    pytest.importorskip("viser")
    from imupose.apps import view

    s = _sample(shared_data)
    d = asf_amc.read_asf_amc(s / "11_01.amc")
    (tmp_path / "11_01.bvh").write_text(bvh.format_bvh(d, precision=8))
    clip, truth = view.load_clip(s / "11_01.amc"), view.load_truth(tmp_path / "11_01.bvh")
    viewer = view.Viewer(0)
    try:
        viewer.show(clip, truth)
        for t in (0, 300, 596):
            viewer.render(t)
            assert f"frame {t} / 596" in viewer.status.content
        np.testing.assert_allclose(viewer._placed(clip, 300), viewer._placed(truth, 300), atol=1e-4)
    finally:
        viewer.stop()
