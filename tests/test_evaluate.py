"""End to end `imupose evaluate` and `imupose predict` on an untrained tiny model (CPU, seconds)."""

import dataclasses
import json
import pathlib
import re

import numpy as np
import pytest

from imupose.apps import cli, predict
from imupose.core import configs
from imupose.data import pipeline as data
from imupose.simulation import sensors, synth

from helpers.models import write_untrained_model

TINY = dataclasses.replace(
    configs.get_config("tiny"),
)
TINY = dataclasses.replace(TINY, model=dataclasses.replace(TINY.model, dense=8, hidden=4))


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A shipped-weights style directory (params.npz + config.json) of an untrained tiny model."""
    return write_untrained_model(tmp_path_factory.mktemp("model"), TINY)


@pytest.fixture
def small_bank(monkeypatch):
    """`data.open_bank` returns a few short procedural clips (train/val/test split)."""
    bank = data.synthetic_bank(TINY, seed=3, n=10)
    monkeypatch.setattr(data, "open_bank", lambda path: bank)
    return bank


@pytest.mark.slow
def test_evaluate_end_to_end(model_dir, small_bank, tmp_path, capsys):
    out = tmp_path / "res.json"
    rc = cli.main(["evaluate", "--checkpoint", str(model_dir), "--data", "BANK", "--mc-samples", "3",
                   "--json", str(out), "--plots", str(tmp_path / "plots"), "--recalibrate"])
    assert rc == 0
    res = json.loads(out.read_text())
    for k in ("mpjae_deg", "per_joint_deg", "global_angle_deg", "sip_deg", "jerk", "coverage_1sigma",
              "coverage_2sigma", "nll", "ece", "spearman_sigma_error", "ause", "sigma_scale", "frames",
              "sequences", "mode", "mc_samples", "fps"):
        assert k in res, k
    assert set(res["mpjae_deg"]) == {"distal", "tracking", "other", "all"}
    assert res["sequences"] == len(small_bank.split("test")) and res["mc_samples"] == 3
    assert res["sigma_scale"] > 0 and np.isfinite(res["nll"])
    # Sigma-scaling, fitted on val, moves the test split's 1-sigma coverage towards 0.683 (an untrained model's
    # sigma is far off, so the effect is large); the scale of the default objective is chosen for that coverage,
    # not for the NLL (that is `--scale-objective nll`, at the end).
    unscaled = res["unscaled"]
    assert abs(res["coverage_1sigma"] - 0.683) < abs(unscaled["coverage_1sigma"] - 0.683) - 0.05, (res, unscaled)
    # What is stored is the input-novelty calibration (its jointly fitted scale and exponent), which
    # inference then applies; the plain scale is reported next to it.
    stored = json.loads((model_dir / "calibration.json").read_text())
    assert stored["sigma_scale"] == pytest.approx(res["novelty"]["scale"])
    assert stored["novelty"]["alpha"] == pytest.approx(res["novelty"]["alpha"])
    assert 0 <= res["novelty"]["coverage_1sigma"] <= 1 and res["novelty"]["distance_median"] > 0
    from imupose.inference import loading

    assert loading.load_model(model_dir).meta["novelty"] is not None
    for name in ("sigma_bands.png", "reliability.png", "sigma_vs_error.png", "per_joint_error.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 1000
    printed = capsys.readouterr().out
    assert "MPJAE" in printed and "input distance" in printed
    # The Gaussian-NLL scale lowers the test split's NLL.
    out_nll = tmp_path / "res-nll.json"
    assert cli.main(["evaluate", "--checkpoint", str(model_dir), "--data", "BANK", "--mc-samples", "3",
                     "--scale-objective", "nll", "--json", str(out_nll)]) == 0
    res_nll = json.loads(out_nll.read_text())
    assert res_nll["sigma_scale_objective"] == "nll" and res_nll["nll"] < res_nll["unscaled"]["nll"]


@pytest.mark.slow
def test_evaluate_with_a_fixed_novelty_alpha(model_dir, small_bank, tmp_path):
    out = tmp_path / "res.json"
    assert cli.main(["evaluate", "--checkpoint", str(model_dir), "--data", "BANK", "--mc-samples", "2",
                     "--novelty-alpha", "0.7", "--json", str(out), "--recalibrate"]) == 0
    res = json.loads(out.read_text())
    assert res["novelty"]["alpha"] == pytest.approx(0.7)
    assert json.loads((model_dir / "calibration.json").read_text())["novelty"]["alpha"] == pytest.approx(0.7)


@pytest.mark.slow
def test_evaluate_online_and_fps(model_dir, small_bank):
    from imupose.evaluation import evaluate

    res = evaluate.run_evaluate(checkpoint=str(model_dir), data="BANK", mode="online", window=(5, 2),
                                mc_samples=1, fps=30.0, perturb="magnetic", store_scale=False, quiet=True)
    assert res["mode"] == "online" and res["fps"] == 30.0 and res["window"] == [5, 2]
    assert res["perturb"] == "magnetic" and res["sigma_scale_saved_to"] is None
    n60 = sum(small_bank.motion(i).num_frames for i in small_bank.split("test"))
    assert res["frames"] < 0.6 * n60  # resampled to half the rate


def test_evaluate_writes_into_the_model_folder_only_with_recalibrate_and_prints_what_it_stored(small_bank, tmp_path,
                                                                                                capsys):
    d = write_untrained_model(tmp_path, TINY)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in d.iterdir())
    assert cli.main(["evaluate", "--checkpoint", str(d), "--data", "BANK", "--mc-samples", "1"]) == 0
    assert sorted((p.name, p.stat().st_mtime_ns) for p in d.iterdir()) == before  # nothing written
    assert "--recalibrate stores" in capsys.readouterr().out
    out = tmp_path / "res.json"
    assert cli.main(["evaluate", "--checkpoint", str(d), "--data", "BANK", "--mc-samples", "1", "--json", str(out),
                     "--recalibrate"]) == 0
    printed = capsys.readouterr().out
    stored = json.loads((d / "calibration.json").read_text())
    m = re.search(r"calibration stored in (\S+) \(read back\): sigma scale ([\d.]+), novelty exponent ([\d.]+); "
                  r"under it test has 1-sigma coverage ([\d.]+)", printed)
    assert m, printed
    assert pathlib.Path(m.group(1)) == d / "calibration.json"
    assert float(m.group(2)) == pytest.approx(stored["sigma_scale"], abs=5e-5)
    assert float(m.group(3)) == pytest.approx(stored["novelty"]["alpha"], abs=5e-4)
    # the coverage printed is the one `predict` gives: the split under the model loaded back from the folder
    from imupose.evaluation import evaluate
    from imupose.inference import loading

    res = json.loads(out.read_text())
    again = evaluate.run_evaluate(checkpoint=str(d), data="BANK", mc_samples=1, sigma_calibration="stored",
                                  quiet=True)
    assert again["stored"]["coverage_1sigma"] == pytest.approx(res["recalibrated"]["coverage_1sigma"], abs=1e-6)
    assert float(m.group(4)) == pytest.approx(res["recalibrated"]["coverage_1sigma"], abs=5e-4)
    assert loading.load_model(d).meta["sigma_scale"] == pytest.approx(res["recalibrated"]["sigma_scale"])


def test_recalibrate_is_refused_where_nothing_can_be_stored(small_bank, tmp_path, capsys):
    d = write_untrained_model(tmp_path, TINY)
    for extra, what in ((["--perturb", "noise"], "--perturb"), (["--sigma-calibration", "stored"], "no val pass")):
        assert cli.main(["evaluate", "--checkpoint", str(d), "--data", "BANK", "--recalibrate", *extra]) == 2
        assert what in capsys.readouterr().err
    assert cli.main(["evaluate", "--checkpoint", "paper6", "--data", "BANK", "--recalibrate"]) == 2
    assert "shipped model" in capsys.readouterr().err
    assert not (d / "calibration.json").exists()


def test_scale_objective_sets_the_val_coverage(model_dir, small_bank):
    """The default scale puts the nominal 68.27% of the val errors within 1 sigma; "nll" is the NLL closed form."""
    from imupose.core.errors import InputError
    from imupose.evaluation import evaluate, metrics
    from imupose.inference import loading

    model = loading.load_model(model_dir)
    res, seqs = evaluate.evaluate_model(model, small_bank, "val", mc_samples=2, seed=4)
    assert res["sigma_scale_objective"] == "coverage"
    assert res["coverage_1sigma"] == pytest.approx(0.6827, abs=0.005)
    nll, _ = evaluate.evaluate_model(model, small_bank, "val", mc_samples=2, seed=4, scale_objective="nll")
    err, sigma = evaluate.sequence_errors(seqs)
    assert nll["sigma_scale"] == pytest.approx(float(np.sqrt(np.mean((err / sigma) ** 2))), rel=1e-6)
    assert nll["mpjae_deg"] == res["mpjae_deg"]
    with pytest.raises(InputError, match="--scale-objective"):
        evaluate.run_evaluate(checkpoint=str(model_dir), data="BANK", scale_objective="median", quiet=True)


def test_cli_and_studies_share_one_pipeline(model_dir, small_bank):
    """`run_evaluate` (the CLI) and `evaluate_model` (demo, experiments) give the same numbers, keys included."""
    from imupose.evaluation import evaluate
    from imupose.inference import loading

    cli_res = evaluate.run_evaluate(checkpoint=str(model_dir), data="BANK", mc_samples=2, seed=4,
                                    store_scale=False, quiet=True)
    lib_res, seqs = evaluate.evaluate_model(loading.load_model(model_dir), small_bank, "test", mc_samples=2,
                                            seed=4, novelty=True)
    assert cli_res["sigma_scale_source"] == lib_res["sigma_scale_source"] == "fitted on val"
    for k in ("mpjae_deg", "sigma_scale", "coverage_1sigma", "nll", "unscaled", "frames"):
        assert cli_res[k] == lib_res[k], k
    assert cli_res["novelty"]["alpha"] == lib_res["novelty"]["alpha"]
    assert len(seqs.names) == lib_res["sequences"] == len(small_bank.split("test"))
    # The val split evaluated: its predictions also fit the scale (one prediction pass, the split's key).
    val_res, _ = evaluate.evaluate_model(loading.load_model(model_dir), small_bank, "val", mc_samples=2, seed=4)
    cli_val = evaluate.run_evaluate(checkpoint=str(model_dir), data="BANK", split="val", mc_samples=2, seed=4,
                                    store_scale=False, quiet=True)
    assert val_res["sigma_scale"] == cli_val["sigma_scale"] and val_res["mpjae_deg"] == cli_val["mpjae_deg"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    m = synth.generate(1, "walk", 1.5, 60.0)
    ori = np.asarray(sensors.synthesize(m.rot, m.fps).ori, np.float32)
    p = tmp_path_factory.mktemp("rec") / "rec.npz"
    np.savez(p, ori=ori, fps=np.float64(60.0))
    return p, ori.shape[0]


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".npz", ".json", ".bvh"])
def test_predict_outputs(model_dir, recording, tmp_path, suffix):
    path, T = recording
    out = tmp_path / f"pred{suffix}"
    rc = cli.main(["predict", "--checkpoint", str(model_dir), "--input", str(path), "--out", str(out),
                   "--mc-samples", "2"])
    assert rc == 0 and out.stat().st_size > 0
    if suffix == ".npz":
        with np.load(out) as z:
            assert z["pose"].shape == (T, 24, 3) and z["sigma"].shape == (T, 15, 3)
            assert z["confidence"].shape == (T,) and float(z["fps"]) == 60.0
            assert np.all(z["pose"][:, [0, 7, 8, 10, 11, 20, 21, 22, 23]] == 0)
            assert np.all((z["confidence"] > 0) & (z["confidence"] <= 1))
    elif suffix == ".json":
        obj = json.loads(out.read_text())
        assert len(obj["pose"]) == T and obj["fps"] == 60.0
    else:
        assert out.read_text().startswith("HIERARCHY")


@pytest.mark.slow
def test_predict_online_and_errors(model_dir, recording, tmp_path, capsys):
    path, T = recording
    pred = predict.run_predict(checkpoint=str(model_dir), input=str(path), out=str(tmp_path / "o.npz"),
                               mode="online", window=(10, 3), mc_samples=1)
    assert pred.pose.shape == (T, 24, 3)
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--input", str(path),
                     "--out", str(tmp_path / "o.txt")]) == 2
    assert cli.main(["predict", "--checkpoint", str(model_dir), "--input", str(tmp_path / "missing.npz"),
                     "--out", str(tmp_path / "o2.npz")]) == 2
    assert not (tmp_path / "o2.npz").exists() and not (tmp_path / "o.txt").exists()
    assert "error" in capsys.readouterr().err


@pytest.mark.slow
def test_predict_stream_from_a_file(model_dir, tmp_path, capsys):
    """`imupose predict --stream` reads frames line by line and writes one JSON line per pose."""
    motion = synth.generate(0, "walk", 1.0, 60.0)
    ori = np.asarray(sensors.synthesize(motion.rot, 60.0).ori)
    lines = tmp_path / "frames.jsonl"
    lines.write_text("".join(json.dumps({"ori": o.tolist()}) + "\n" for o in ori))
    rc = cli.main(["predict", "--checkpoint", str(model_dir), "--stream", "--input", str(lines),
                   "--mc-samples", "1", "--window", "10,5", "--stride", "8"])
    assert rc == 0
    out = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [o["frame"] for o in out] == list(range(len(ori)))
    assert np.asarray(out[0]["pose"]).shape == (24, 3) and np.asarray(out[0]["sigma"]).shape == (15, 3)
