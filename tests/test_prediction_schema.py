"""A real `imupose predict` output (npz and json) against the one written-down schema (`io.prediction_schema`)."""

import dataclasses
import json
import pathlib

import numpy as np
import pytest

from imupose.apps import cli
from imupose.core import configs
from imupose.io import prediction_schema as schema
from imupose.simulation import sensors, synth

from helpers.models import write_untrained_model

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "prediction_schema.md"


@pytest.fixture(scope="module")
def predicted(tmp_path_factory):
    """{format: path} of one `imupose predict` run per format, on a 1.5 s 60 Hz recording (T frames)."""
    root = tmp_path_factory.mktemp("schema")
    cfg = configs.get_config("tiny")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dense=8, hidden=4))
    model_dir = write_untrained_model(root, cfg)
    m = synth.generate(1, "walk", 1.5, 60.0)
    ori = np.asarray(sensors.synthesize(m.rot, m.fps).ori, np.float32)
    np.savez(root / "rec.npz", ori=ori, fps=np.float64(60.0))
    out = {}
    for fmt in ("npz", "json"):
        out[fmt] = root / f"pred.{fmt}"
        assert cli.main(["predict", "--checkpoint", str(model_dir), "--input", str(root / "rec.npz"),
                         "--out", str(out[fmt]), "--mc-samples", "2"]) == 0
    return out, ori.shape[0]


def _json_shape(v):
    """(shape, leaf values) of nested JSON lists."""
    if isinstance(v, list):
        inner = [_json_shape(x) for x in v]
        shapes = {s for s, _ in inner}
        assert len(shapes) <= 1, "ragged list"
        return (len(v),) + (shapes.pop() if shapes else ()), [x for _, xs in inner for x in xs]
    return (), [v]


@pytest.mark.slow
def test_npz_matches_the_schema(predicted):
    paths, T = predicted
    with np.load(paths["npz"]) as z:
        assert set(z.files) == schema.keys("npz"), "a key was added or removed: update io/prediction_schema.py"
        for k in z.files:
            f, a = schema.FIELDS[k], z[k]
            assert a.shape == schema.shape_of(f, T), k
            assert (a.dtype.kind == "U") if f.dtype == "str" else (a.dtype == np.dtype(f.dtype)), (k, a.dtype)
            if a.dtype.kind == "f" and not f.nullable:
                assert np.all(np.isfinite(a)), k
        assert float(z["fps"]) == 60.0 and np.all(z["pose"][:, 0] == 0)
        assert np.all(np.abs(z["pose"]) <= np.pi + 1e-5)  # axis-angle radians
        assert np.all((z["confidence"] > 0) & (z["confidence"] <= 1)) and np.all(z["sigma"] > 0)


@pytest.mark.slow
def test_json_matches_the_schema(predicted):
    paths, T = predicted
    obj = json.loads(paths["json"].read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert set(obj) == schema.keys("json"), "a key was added or removed: update io/prediction_schema.py"
    for k, v in obj.items():
        f = schema.FIELDS[k]
        if f.dtype == "object":
            assert isinstance(v, dict), k
            continue
        shape, leaves = _json_shape(v)
        assert shape == schema.shape_of(f, T), k
        ok = {"str": (str,), "bool": (bool,)}.get(f.dtype, (int,) if f.dtype.startswith("int") else (int, float))
        assert all((isinstance(x, ok) and (f.dtype == "bool") == isinstance(x, bool)) or (f.nullable and x is None)
                   for x in leaves), k
    assert obj["info"]["input_fps"] == obj["fps"] == 60.0 and obj["info"]["model_fps"] == 60.0


def test_docs_hold_the_schema_table():
    assert schema.markdown_table() in DOC.read_text(), "regenerate: python -m imupose.io.prediction_schema"


def _stream_lines(model_dir, tmp_path, lines, capsys):
    src = tmp_path / "in.jsonl"
    src.write_text("\n".join(lines) + "\n")
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--stream", "--input", str(src),
                     "--mc-samples", "2", "--window", "4,2", "--stride", "3"]) == 0
    return [json.loads(x, parse_constant=lambda c: pytest.fail(f"{c} in a stream line"))
            for x in capsys.readouterr().out.splitlines()]


@pytest.mark.slow
def test_stream_lines_match_the_schema_and_carry_the_presence_mask(tmp_path, capsys):
    """Every stream line has exactly `STREAM_FIELDS`; a null forearm sensor on some lines marks them (sensor and
    the joints it drives), raises those joints' sigma to the floor, and leaves the other lines all-present."""
    from imupose.geometry import skeleton
    from imupose.inference import loading, missing

    cfg = configs.get_config("tiny")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dense=8, hidden=4))
    model_dir = write_untrained_model(tmp_path, cfg)
    m = synth.generate(2, "walk", 1.0, cfg.data.fps)
    ori = np.asarray(sensors.synthesize(m.rot, m.fps).ori, np.float64)
    arm = skeleton.SENSOR_NAMES.index("left_forearm")
    gap = set(range(10, 20))
    lines = [json.dumps({"ori": [None if (t in gap and s == arm) else ori[t, s].tolist() for s in range(6)]})
             for t in range(ori.shape[0])]
    out = _stream_lines(model_dir, tmp_path, lines, capsys)
    assert [r["frame"] for r in out] == list(range(ori.shape[0]))
    for r in out:
        assert set(r) == set(schema.STREAM_FIELDS), "a key was added or removed: update STREAM_FIELDS"
        for k, f in schema.STREAM_FIELDS.items():
            assert _json_shape(r[k])[0] == f.shape, k
    present = np.ones(6, bool)
    present[arm] = False
    observed = skeleton.observed_joints(present)
    assert not observed.all()
    floor = missing.missing_sensor_floor(loading.load_model(model_dir))
    for r in out:
        if r["frame"] in gap:
            assert r["sensor_present"] == present.tolist() and r["joint_observed"] == observed.tolist()
            sig = np.asarray(r["sigma"])
            assert np.all(sig[~observed] >= floor[~observed] - 1e-6)
        else:
            assert all(r["sensor_present"]) and all(r["joint_observed"])


def test_stream_without_the_pelvis_is_one_line(tmp_path, capsys):
    cfg = configs.get_config("tiny")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dense=8, hidden=4))
    model_dir = write_untrained_model(tmp_path, cfg)
    src = tmp_path / "in.jsonl"
    from imupose.geometry import skeleton
    ori = [np.eye(3).tolist()] * 6
    ori[skeleton.ROOT_SENSOR] = None
    src.write_text(json.dumps({"ori": ori}) + "\n")
    # default: the line is reported (line number, reason) and skipped; the stream ends normally
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--stream", "--input", str(src)]) == 0
    err = capsys.readouterr().err
    assert "skipped line 1: the pelvis sensor is null" in err and "Traceback" not in err
    # --on-error stop: one error line, exit 2
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--stream", "--input", str(src),
                     "--on-error", "stop"]) == 2
    errors = [x for x in capsys.readouterr().err.splitlines() if "error" in x]
    assert len(errors) == 1 and "line 1: the pelvis" in errors[0]


def test_docs_hold_the_stream_table():
    assert schema.markdown_table(schema.STREAM_FIELDS) in DOC.read_text()
