"""The experiment scripts end to end on a tiny on-disk bank, with tiny models and a few training steps.

The bank: procedural motions written as Bandai-style BVH names (contents walk / run / wave-left-hand),
prepared at 30 fps (`content_bank` in conftest.py). One test per script; all share one session-scoped models
directory, so a config trained by one script (same overrides, budget and bank) is reused by the next, as the
scripts do with --models-dir. The script tests form one xdist group (pyproject: --dist loadgroup), so under
`-n 2` they run in this order on one worker and each config trains once; run alone, a script trains what it
needs, and the assertions about sharing check what the earlier scripts of this session left.
"""

import importlib.util
import json
import pathlib

import numpy as np
import pytest

from imupose.core import configs
from imupose.data import bank as bank_lib
from imupose.data import subsets
from imupose.simulation import perturb

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"
TINY = ["--budget", "3", "--mc", "2", "--set", "model.dense=16", "--set", "model.hidden=8",
        "--set", "data.window=40", "--set", "train.batch_size=4", "--set", "train.eval_every=3"]


def SCRIPTS(test):
    """The script tests: slow (each trains or evaluates tiny models), and one xdist group, run in file order."""
    return pytest.mark.slow(pytest.mark.xdist_group("experiment-scripts")(test))


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def env(content_bank, tmp_path_factory):
    """The bank, the shared models directory, and `ran`: each script's results, in the order they ran."""
    root = tmp_path_factory.mktemp("experiments")
    return {"bank": content_bank, "models": root / "models", "root": root, "ran": {}}


def _run(env, name, *extra):
    work = env["root"] / name
    before = set(env["models"].iterdir()) if env["models"].is_dir() else set()
    _script(name).main(["--bank", str(env["bank"]), "--workdir", str(work), "--models-dir", str(env["models"]),
                        *TINY, *extra])
    res = json.loads((work / "results.json").read_text())
    assert res["experiment"] == name and res["budget"] == "3"
    assert (work / "table.md").read_text().count("|") > 10
    env["ran"][name] = res
    env["before"] = before
    return res, work


def _shared(env, info: dict, earlier: str, path) -> None:
    """`info` (a model a script used) is reused from the models directory iff it was there before the script ran;
    when the script `earlier` ran before in this session, it is that script's model (`path` into its results)."""
    wd = pathlib.Path(info["workdir"])
    assert info["reused"] == (wd in env["before"]), info
    if earlier in env["ran"]:
        ref = env["ran"][earlier]
        for key in path:
            ref = ref[key]
        assert info["reused"] and wd == pathlib.Path(ref), (info, earlier)


@pytest.mark.slow
def test_content_parsing_and_hold_out(env):
    assert subsets.content_of("x.tar.xz:data/dataset-2_walk-turn-left_active_001.bvh") == "walk-turn-left"
    assert subsets.content_of("dataset-2_run_normal_012") == "run"
    b = bank_lib.Bank(env["bank"])
    assert subsets.contents(b) == {"walk": 5, "run": 4, "wave-left-hand": 3}
    seen, unseen = subsets.hold_out(b, "run", 0.2, 0.1)
    runs = {i for i in range(len(b.names)) if subsets.content_of(b.names[i]) == "run"}
    assert not runs & {i for s in ("train", "val", "test") for i in seen.split(s)}
    parts = [set(unseen.split(s)) for s in ("train", "val", "test")]
    assert set().union(*parts) == runs and sum(map(len, parts)) == len(runs) and all(parts)
    with pytest.raises(Exception, match="not in the bank"):
        subsets.hold_out(b, "swim")
    # several contents held out together (issue 18's LOCO: run of both Bandai sets and dash of ds1)
    seen2, unseen2 = subsets.hold_out(b, "run, wave-left-hand", 0.2, 0.1)
    out = {subsets.content_of(b.names[i]) for s in ("train", "val", "test") for i in unseen2.split(s)}
    assert out == {"run", "wave-left-hand"}
    assert {subsets.content_of(b.names[i]) for s in ("train", "val", "test") for i in seen2.split(s)} == {"walk"}
    with pytest.raises(Exception, match="'swim' not in the bank"):
        subsets.hold_out(b, "run,swim")


@pytest.mark.slow
def test_content_families_and_clips(env):
    b = bank_lib.Bank(env["bank"])
    assert subsets.family(b, "wave") == ["wave-left-hand"] and subsets.family(b, "walk") == ["walk"]
    assert subsets.family(b, "wave-left-hand") == ["wave-left-hand"]
    with pytest.raises(Exception, match="no content 'wav'"):
        subsets.family(b, "wav")  # a prefix must end at a hyphen
    rest = subsets.exclude_contents(b, ["run", "wave-left-hand"])
    kept = {subsets.content_of(b.names[i]) for s in ("train", "val", "test") for i in rest.split(s)}
    assert kept == {"walk"}
    clips = subsets.content_clips(b, ["wave-left-hand"])
    assert not clips.split("train") and not clips.split("val") and len(clips.split("test")) == 3
    assert len(subsets.content_clips(b, ["walk"], max_clips=2).split("test")) == 2


@pytest.mark.slow
def test_geometry_perturbation_changes_accelerations_only(env):
    import numpy as np

    from imupose.core import configs
    from imupose.data import pipeline as data

    b = bank_lib.Bank(env["bank"])
    cfg = configs.get_config("dip9acc", ["data.fps=30"])
    clean = [np.asarray(x.x) for x, _ in data.make_eval_batches(cfg, b, "test")]
    same = [np.asarray(x.x) for x, _ in data.make_eval_batches(cfg, b, "test", body=perturb.BodyPerturbation.of())]
    moved = [np.asarray(x.x) for x, _ in data.make_eval_batches(cfg, b, "test",
                                                                  body=perturb.BodyPerturbation.of(0.1, 0.25))]
    np.testing.assert_allclose(np.concatenate(same), np.concatenate(clean), atol=1e-4)
    ori = slice(0, 45)  # five rotmat9 sensors
    np.testing.assert_allclose(np.concatenate(moved)[..., ori], np.concatenate(clean)[..., ori], atol=1e-5)
    assert np.abs(np.concatenate(moved)[..., 45:] - np.concatenate(clean)[..., 45:]).max() > 1e-3


@SCRIPTS
def test_table1(env):
    res, _ = _run(env, "table1", "--configs", "paper6,dip9acc")
    assert set(res["models"]) == {"paper6", "dip9acc"}
    m = res["models"]["paper6"]["test"]
    assert set(m["mpjae_deg"]) >= {"distal", "tracking", "other"} and "coverage_1sigma" in m["unscaled"]
    assert res["status"] == "not a real budget"


@SCRIPTS
def test_table3_fps(env):
    res, _ = _run(env, "table3_fps", "--rates", "60,30")
    assert set(res["rates"]) == {"60", "30"}
    assert res["rates"]["60"]["note"] == "interpolated" and res["capture_fps"] == 30.0
    _shared(env, res["model"], "table1", ("models", "paper6", "train", "workdir"))  # table 1's paper6


@SCRIPTS
def test_table4_magnetic(env):
    res, _ = _run(env, "table4_magnetic", "--configs", "paper6")
    assert set(res["models"]["paper6"]) >= {"none", "magnetic"}


@SCRIPTS
def test_window_grid(env):
    res, work = _run(env, "window_grid", "--past", "5", "--future", "0,5")
    assert len(res["mpjae_all_deg"]) == 1 and len(res["jerk"][0]) == 2
    assert (work / "window_grid.png").stat().st_size > 1000


@SCRIPTS
def test_uncertainty(env):
    res, work = _run(env, "uncertainty")
    assert (work / "reliability_before_after.png").stat().st_size > 1000
    assert (work / "plots" / "sigma_bands.png").stat().st_size > 1000
    assert len(res["results"]) == 2


@SCRIPTS
def test_accel_robustness(env):
    res, _ = _run(env, "accel_robustness")
    p6 = res["models"]["paper6"]
    # Orientation-only inputs do not see bone lengths or sensor placement.
    assert p6["both"]["mpjae_deg"]["all"] == pytest.approx(p6["nominal"]["mpjae_deg"]["all"], abs=1e-3)
    assert set(res["models"]["dip9acc"]) >= {"nominal", "bone lengths", "sensor placement", "both"}


@SCRIPTS
def test_domain_shift(env):
    res, work = _run(env, "domain_shift", "--finetune-budget", "3", "--calibration-holdouts", "walk")
    assert res["content"] == "run" and len(res["results"]) == 4
    assert res["finetune_model"]["init_from"]
    held = res["results"]["before fine-tuning / held-out run"]["novelty"]
    assert 0 <= held["coverage_1sigma"] <= 1 and held["alpha"] >= 0 and held["distance_median"] > 0
    cross = res["cross_content"]
    assert cross["families"]["walk"]["contents"] == ["walk"] and cross["families"]["walk"]["unseen_clips"] == 5
    assert "no-run-no-walk" in cross["families"]["walk"]["model"]["workdir"]
    held_x = res["results"]["before fine-tuning / held-out run"]["novelty_cross"]
    assert held_x["alpha"] == pytest.approx(cross["alpha"], abs=1e-6)
    assert "cross-content α" in (work / "table.md").read_text()
    split = res["results"]["before fine-tuning / held-out run"]["posture_split"]
    assert split["clips"] == res["views"]["unseen"]["split"]["test"]
    assert split["offset_deg"]["all"] <= split["component_deg"]["all"] + 1e-9
    assert res["results"]["before fine-tuning / seen test"]["stored"]["scale"] > 0
    # --init-from the same base and --no-finetune: the before rows again, nothing trained.
    again, _ = _run(env, "domain_shift", "--init-from", res["base_model"]["workdir"], "--no-finetune")
    assert set(again["results"]) == {"before fine-tuning / seen test", "before fine-tuning / held-out run"}
    assert again["finetune_model"] is None and env["before"] == set(env["models"].iterdir())
    assert "after, on the held-out val clips" not in (env["root"] / "domain_shift" / "table.md").read_text()
    assert again["results"]["before fine-tuning / held-out run"]["mpjae_deg"] == pytest.approx(
        res["results"]["before fine-tuning / held-out run"]["mpjae_deg"])


@SCRIPTS
def test_novelty_features(env):
    """Its `frame` row is experiment 6's stored-style calibration and cross-content alpha, from the same models."""
    ds = env["ran"].get("domain_shift") or {}
    if not ds.get("cross_content"):  # its models come from the models directory where test_domain_shift ran
        ds, _ = _run(env, "domain_shift", "--no-finetune", "--calibration-holdouts", "walk")
    walk = ds["cross_content"]["families"]["walk"]
    res, work = _run(env, "novelty_features", "--checkpoint", ds["base_model"]["workdir"],
                     "--transfer-checkpoint", walk["model"]["workdir"])
    rows = {r["distance feature"]: r for r in res["rows"]}
    assert set(rows) == set(_script("novelty_features").FEATURES)
    held = ds["results"]["before fine-tuning / held-out run"]["novelty"]
    assert rows["frame"]["alpha"] == pytest.approx(held["alpha"], abs=1e-6)
    assert rows["frame"]["1σ cov (held out)"] == pytest.approx(held["coverage_1sigma"], abs=1e-6)
    assert rows["frame"]["alpha (cross-content)"] == pytest.approx(walk["alpha"], abs=1e-6)
    assert all(0 <= r["1σ cov (held out, cross-content alpha)"] <= 1 for r in rows.values())
    cached = {p.name: p.stat().st_mtime_ns for p in work.glob("pred-*.npz")}
    assert sorted(cached) == [
        "pred-held-out-test.npz", "pred-no-walk-on-it.npz", "pred-no-walk-val.npz", "pred-seen-val.npz"]
    # Re-run on the same workdir: the predictions come from the cache, except those of a model that changed.
    again, _ = _run(env, "novelty_features", "--checkpoint", walk["model"]["workdir"],
                    "--transfer-checkpoint", walk["model"]["workdir"])
    now = {p.name: p.stat().st_mtime_ns for p in work.glob("pred-*.npz")}
    assert [n for n in sorted(now) if now[n] != cached[n]] == ["pred-held-out-test.npz", "pred-seen-val.npz"]
    assert again["rows"][0]["alpha (cross-content)"] == pytest.approx(rows["frame"]["alpha (cross-content)"])


def test_novelty_feature_helpers():
    nf = _script("novelty_features")
    x = np.stack([np.arange(5.0), np.zeros(5)], axis=1)
    assert nf.features(x, "vel", 30.0) == pytest.approx(np.stack([np.full(5, 30.0), np.zeros(5)], axis=1))
    assert nf.features(x, "frame+vel-1s", 30.0).shape == (5, 4)
    assert nf.window_mean(np.array([0.0, 3.0, 0.0, 3.0]), 3) == pytest.approx([1.5, 1.0, 2.0, 1.5])


@SCRIPTS
def test_cross_content(env):
    cc, _ = _run(env, "cross_content", "--families", "wave")
    fam = cc["cross_content"]["families"]["wave"]
    assert fam["contents"] == ["wave-left-hand"] and fam["unseen_clips"] == 3
    assert cc["cross_content"]["alpha"] == pytest.approx(fam["alpha"]) and 0 <= fam["alpha"] <= 3
    assert 0 <= fam["coverage_1sigma_unseen"] <= 1


@SCRIPTS
def test_ensemble(env):
    ens, _ = _run(env, "ensemble", "--k", "2", "--member-set", "model.hidden=8")
    _shared(env, ens["mc_model"], "domain_shift", ("base_model", "workdir"))  # experiment 6's seen-contents model
    assert len(ens["methods"]) == 3


@SCRIPTS
def test_bf16_accuracy(env):
    bf, _ = _run(env, "bf16_accuracy")
    _shared(env, bf["models"]["float32"]["train"], "table1", ("models", "paper6", "train", "workdir"))
    assert set(bf["bf16_minus_fp32_deg"]["dropout off"]) == {"distal", "tracking", "other", "all"}


def test_budget_parsing():
    common = _script("common")
    assert common.parse_budget("30m")[1] == {"minutes": 30.0}
    assert common.parse_budget("2h")[1] == {"minutes": 120.0}
    assert common.parse_budget("500steps")[1] == {"steps": 500}
    with pytest.raises(SystemExit):
        common.parse_budget("soon")
    # The label a trained model records and prints is its own config's budget (a fine-tune's, not --budget).
    for text, label in (("30m", "30m"), ("2h", "120m"), ("500", "500steps"), ("45s", "0.75m")):
        assert common.budget_label(configs.get_config("paper6", common.parse_budget(text)[0]).train) == label


def test_limit_spreads_clips_over_the_split():
    names = [f"dataset-2_{c}_normal_{i:03d}" for c in ("run", "walk", "wave-left-hand") for i in range(20)]
    assert subsets.spread(list(range(60)), 6) == [0, 12, 24, 35, 47, 59]
    assert subsets.spread([3, 4], 5) == [3, 4] and subsets.spread([1, 2], 0) == []
    contents = {subsets.content_of(names[i]) for i in subsets.spread(range(60), 3)}
    assert contents == {"run", "walk", "wave-left-hand"}, "a spread must not be one content's clips"


def test_pretrain_recipe_options():
    """--precision / --batch-size set both phases' matmul dtype and batch, with the learning rate (the
    fine-tuning phase's own 5e-4 too) scaled by the sqrt rule; without them the configs are unchanged."""
    import argparse

    from imupose.core import configs

    pre = _script("pretrain")
    phase = ["train.max_minutes=1", "train.learning_rate=0.0005"]
    a = argparse.Namespace(config="paper6", precision="bfloat16", batch_size=64, lr_rule="sqrt", lr_scale=1.0, set=[])
    cfg = pre._with_recipe(a, phase)
    assert cfg.model.matmul_dtype == "bfloat16" and cfg.train.batch_size == 64
    assert abs(cfg.train.learning_rate - 0.001) < 1e-9 and cfg.train.decay_steps == 1250  # 5e-4 x sqrt(4)
    plain = argparse.Namespace(config="paper6", precision=None, batch_size=None, lr_rule="sqrt", lr_scale=1.0, set=[])
    assert pre._with_recipe(plain, phase) == configs.get_config("paper6", phase)


@pytest.mark.slow
def test_compare_models(content_bank, tmp_path):
    """Two models on each Bandai set's test clips (here one set, so no 'all' row), stored calibration."""
    import dataclasses

    from imupose.core import configs

    from helpers.models import write_untrained_model

    cfg = configs.get_config("tiny")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dense=8, hidden=4))
    a = write_untrained_model((tmp_path / "a").mkdir() or tmp_path / "a", cfg, seed=0)
    b = write_untrained_model((tmp_path / "b").mkdir() or tmp_path / "b", cfg, seed=1)
    rows = _script("compare_models").main(["--bank", str(content_bank), "--models", str(a), str(b), "--mc", "2",
                                          "--workdir", str(tmp_path / "out")])
    assert [(r["model"], r["test"]) for r in rows] == [(str(a), "ds2"), (str(b), "ds2")]
    assert rows[0]["mpjae_deg"] != rows[1]["mpjae_deg"] and 0 <= rows[0]["coverage_1sigma_stored"] <= 1
    md = (tmp_path / "out" / "compare.md").read_text()
    assert md.count("\n") == 4 and json.loads((tmp_path / "out" / "compare.json").read_text())["rows"] == rows
