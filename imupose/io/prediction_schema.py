"""The keys, shapes, dtypes and units of an `imupose predict` output file (.npz and .json), written down once.

`docs/prediction_schema.md` holds `markdown_table()` verbatim and tests/test_prediction_schema.py checks a real
`imupose predict` output of each format against `FIELDS`: a key added to the files is one more line here (the
test fails until it is), and the docs follow with `python -m imupose.io.prediction_schema`.
"""

from __future__ import annotations

from typing import NamedTuple


class Field(NamedTuple):
    """One key of a prediction file.

    shape: dimensions, "T" = frames (one per input frame, at the recording's rate `fps`); () = a scalar.
    dtype: the npz dtype ("str" = a numpy unicode string); in JSON numbers are nested lists of numbers.
    unit: physical unit ("1" = dimensionless, "-" = none).
    meaning: what it is.
    nullable: NaN in the npz may occur (JSON null).
    formats: the file types that have it.
    """

    shape: tuple
    dtype: str
    unit: str
    meaning: str
    nullable: bool = False
    formats: tuple = ("npz", "json")


FIELDS: dict[str, Field] = {
    "pose": Field(("T", 24, 3), "float32", "rad", "SMPL-24 local axis-angle; the 9 joints the model does not "
                  "predict (root included) are 0"),
    "sigma": Field(("T", 15, 3), "float32", "rad", "calibrated std per exp-map component of the 15 predicted "
                   "joints (`predicted_joints` order): the stored scale and input-novelty term applied"),
    "sigma_epistemic": Field(("T", 15, 3), "float32", "rad", "MC-dropout part of `sigma` (eq. 7)"),
    "sigma_aleatoric": Field(("T", 15, 3), "float32", "rad", "sigma-head part of `sigma` (eq. 8)"),
    "confidence": Field(("T",), "float32", "1", "exp(-rms(sigma) / 10 deg) per frame, in (0, 1]"),
    "root": Field(("T", 3), "float32", "rad", "axis-angle of the pelvis sensor's R_world_pelvis (Y up; measured, "
                  "not predicted)"),
    "input_distance": Field(("T",), "float32", "1", "distance of the frame's input from the calibration inputs "
                            "(1 = typical, > 2 rare in-domain); NaN when the model has no novelty calibration",
                            nullable=True),
    "sensor_present": Field((6,), "bool", "-", "False where the recording had no sensor (a stand-in input), "
                            "`skeleton.SENSOR_NAMES` order"),
    "joint_observed": Field((15,), "bool", "-", "False where no present sensor constrains the joint (its sigma is "
                            "then at least the joint's angle std over the training data)"),
    "sigma_calibrated": Field((), "bool", "-", "False when the model has no stored calibration (calibration.json, "
                              "written by `imupose evaluate --recalibrate`): `sigma` is then the model's raw, "
                              "uncalibrated sigma"),
    "fps": Field((), "float64", "Hz", "frame rate of every T axis: the recording's (the model's own rate may "
                 "differ, `info.model_fps`)"),
    "poses": Field(("T", 72), "float32", "rad", "AMASS layout: root orientation (Z-up world) then the 23 body "
                   "joints, axis-angle"),
    "trans": Field(("T", 3), "float32", "m", "AMASS layout root translation (Z up, lowest foot at z = 0), "
                   "estimated from the pose"),
    "betas": Field((10,), "float32", "-", "SMPL shape: zeros (neutral)"),
    "gender": Field((), "str", "-", "\"neutral\""),
    "mocap_framerate": Field((), "float64", "Hz", "AMASS name for `fps`"),
    "joint_names": Field((24,), "str", "-", "SMPL-24 joint names, `pose` order"),
    "predicted_joints": Field((15,), "int32", "-", "indices into the 24 joints of the 15 `sigma` rows"),
    "info": Field((), "object", "-", "settings: checkpoint, input, mode, window (frames at the model's rate), "
                  "window_seconds, model_fps, input_fps, mc_samples, seed, sigma_scale, novelty_alpha, confidence, smooth "
                  "(null, or the smoother used: then pose and sigma are its posterior mean and std)",
                  formats=("json",)),
    "units": Field((), "object", "-", "units of the main keys, in words", formats=("json",)),
}


# One JSON line of `imupose predict --stream` per pose (`imupose.inference.stream.run_stream`); shapes are of
# that one frame.
STREAM_FIELDS: dict[str, Field] = {
    "frame": Field((), "int", "-", "0-based index of the input line (frame) this pose belongs to", formats=("stream",)),
    "pose": Field((24, 3), "float", "rad", "SMPL local axis-angle of the 24 joints; the 9 the model does not "
                  "predict (the root included) are zero", formats=("stream",)),
    "sigma": Field((15, 3), "float", "rad", "calibrated std per exp-map component of the 15 predicted joints "
                   "(`PREDICTED_JOINTS` order); at least the joint's angle std where no present sensor drives it",
                   formats=("stream",)),
    "confidence": Field((), "float", "1", "exp(-rms(sigma) / 10 deg), in (0, 1]", formats=("stream",)),
    "sensor_present": Field((6,), "bool", "-", "False where that sensor was null on the input line (its input was "
                            "the pelvis orientation)", formats=("stream",)),
    "joint_observed": Field((15,), "bool", "-", "False where no present sensor constrains the joint "
                            "(`skeleton.observed_joints`)", formats=("stream",)),
}


def keys(fmt: str) -> set[str]:
    """The keys a prediction file of format "npz" or "json" has."""
    return {k for k, f in FIELDS.items() if fmt in f.formats}


def shape_of(field: Field, num_frames: int) -> tuple[int, ...]:
    """The concrete shape of a field for a recording of `num_frames` frames."""
    return tuple(num_frames if d == "T" else int(d) for d in field.shape)


def markdown_table(fields: dict[str, Field] | None = None) -> str:
    """The schema (`FIELDS`, or e.g. `STREAM_FIELDS`) as a Markdown table of docs/prediction_schema.md."""
    rows = ["| key | shape | dtype (npz) | unit | files | meaning |", "|---|---|---|---|---|---|"]
    for k, f in (FIELDS if fields is None else fields).items():
        shape = "(" + ", ".join(str(d) for d in f.shape) + ("," if len(f.shape) == 1 else "") + ")"
        rows.append(f"| `{k}` | {shape} | {f.dtype} | {f.unit} | {', '.join(f.formats)} | {f.meaning} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(markdown_table())
    print("\n### Stream lines (`imupose predict --stream`)\n")
    print(markdown_table(STREAM_FIELDS))
