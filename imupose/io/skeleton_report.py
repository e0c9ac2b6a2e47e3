"""`imupose inspect FILE`: what the retargeting makes of a BVH or AMC file (detected skeleton, joint map, frame rate,
units, up axis, self-check), and the joint map as JSON for the user to edit (`--write-map`)."""

from __future__ import annotations

import dataclasses
import os

from imupose.core import errors, fileio
from imupose.io import mocap, retarget, retarget_check, skeleton_detect


@dataclasses.dataclass(frozen=True)
class Report:
    file: str
    joints: tuple[str, ...]
    frames: int
    fps: float
    detection: skeleton_detect.Detection
    check: retarget_check.CheckResult


def inspect_file(path, skeleton="auto") -> Report:
    """Parses, detects (or takes `skeleton`), retargets and self-checks one file.

    Raises:
      InputError: unreadable file, no humanoid found (the message says what is missing).
    """
    path = os.fspath(path)
    if path.lower().endswith(".npz"):
        raise errors.InputError(f"{path}: an AMASS/SMPL npz has no skeleton to inspect (it is SMPL already)")
    try:
        d = mocap.parse_skeletal(path, fileio.read_bytes(path))
        if skeleton in (None, "auto"):
            det = skeleton_detect.detect(d)
        else:
            jm = retarget.resolve(mocap.check_skeleton(skeleton), d.skeleton.names)
            det = skeleton_detect.Detection(jm, "given", "+Y" if jm.world == retarget.JointMap.world else "see map",
                                            skeleton_detect.UNITS.get(jm.unit, str(jm.unit)))
        rot, _ = retarget.retarget(d, det.joint_map)
        check = retarget_check.check(d, det.joint_map, rot)
    except errors.InputError as e:
        msg = str(e)
        raise errors.InputError(msg if msg.startswith(path) else f"{path}: {msg}") from None
    return Report(path, d.skeleton.names, d.num_frames, d.fps, det, check)


def as_json(r: Report) -> dict:
    jm = r.detection.joint_map
    return {"file": r.file, "frames": r.frames, "fps": r.fps, "joints_in_file": len(r.joints),
            "skeleton": jm.name, "method": r.detection.method, "rest": jm.rest, "units": r.detection.unit_name,
            "up_axis": r.detection.up_axis, "joint_map": retarget.joint_map_json(jm),
            "notes": list(r.detection.notes), "self_check": r.check.summary()}


def format_report(r: Report) -> str:
    jm = r.detection.joint_map
    how = {"built-in": "built-in map, by joint names", "structure": "detected by structure",
           "given": "the map given with --skeleton"}[r.detection.method]
    lines = [f"file       {r.file}",
             f"frames     {r.frames} at {r.fps:g} fps ({r.frames / r.fps:.1f} s)",
             f"skeleton   {jm.name} ({how}); {len(r.joints)} joints in the file, {len(jm.joints)} mapped",
             f"units      {r.detection.unit_name}",
             f"up axis    {r.detection.up_axis}",
             f"rest pose  {jm.rest}" + (" (zero pose taken as the T-pose)" if jm.rest == "tpose"
                                       else " (T-pose reference built from the bones and the motion)")]
    lines.append("joint map  SMPL joint <- file joint")
    for k in retarget.SMPL:
        if k in jm.joints:
            lines.append(f"  {k:<15} {jm.joints[k]}")
    unmapped = [k for k in retarget.SMPL if k not in jm.joints]
    if unmapped:
        lines.append(f"  (identity: {', '.join(unmapped)})")
    for n in r.detection.notes:
        lines.append(f"note       {n}")
    c = r.check
    worst = max(c.position_dev.values(), default=0.0)
    hinges = ", ".join(f"{k} {'untested' if v is None else f'{v:.2f}'}" for k, v in c.hinges.items())
    lines.append(f"self-check {'passed' if c.ok else 'FAILED'}: worst segment {worst:.1%} of the height "
                 f"(limit {retarget_check.POSITION_TOL:.0%}); hinges {hinges} (limit {retarget_check.HINGE_TOL})")
    for p in c.problems:
        lines.append(f"  {p}")
    return "\n".join(lines)


def write_map(r: Report, path) -> None:
    """Writes the report's joint map as JSON (`retarget.load_joint_map` reads it back)."""
    d = retarget.joint_map_json(r.detection.joint_map)
    with open(os.fspath(path), "w") as f:
        f.write(fileio.dumps_json(d, indent=1) + "\n")
