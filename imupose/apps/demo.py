"""`imupose demo`: shipped real motion, then procedural motion -> virtual IMUs with noise -> pose with uncertainty
-> a report folder (metrics, plots, a GIF, and a prediction file for `imupose view`)."""

from __future__ import annotations

import os
import pathlib
import sys
import time

import numpy as np

from imupose.apps.caches import cache_dir
from imupose.core import configs, fileio
from imupose.core.errors import InputError
from imupose.data import bank as bank_lib
from imupose.data import pipeline as data, subsets
from imupose.evaluation import evaluate
from imupose.evaluation import plots as viz
from imupose.inference import loading
from imupose.simulation import synth
from imupose.training import checkpoint, train

DEMO_KINDS = ("walk", "wave", "turn", "raise", "mixed")
# Settings of the stand-in model trained when no shipped weights are installed: small enough to train
# in about a minute on 2 CPU cores (it is a smoke model, not the paper's).
FALLBACK_OVERRIDES = (
    "model.dense=96", "model.hidden=96", "data.window=120", "train.batch_size=8",
    "train.max_steps=400", "train.max_minutes=1.5", "train.eval_every=200", "train.patience=100",
)
FALLBACK_SEQUENCES = 120


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def fallback_model(seed: int = 0) -> tuple[checkpoint.LoadedModel, str]:
    """A small paper6-shaped model trained on procedural motion (cached after the first run)."""
    cfg = configs.get_config("tiny", list(FALLBACK_OVERRIDES) + [f"train.seed={seed}"])
    cfg = configs.Config(name="demo-fallback", model=cfg.model, data=cfg.data, train=cfg.train)
    workdir = cache_dir() / f"demo-fallback-s{seed}"
    note = (f"no shipped 'paper6' weights in this install: using a small stand-in model (hidden "
            f"{cfg.model.hidden}) trained on procedural motion, cached in {workdir}. Its numbers say "
            "nothing about the paper model's accuracy.")
    if not (workdir / "ckpt").exists() or not any((workdir / "ckpt").iterdir()):
        _say(f"[demo] {note}\n[demo] training it now (about a minute, once)...")
        motions = synth.generate_set(seed + 1000, FALLBACK_SEQUENCES, 4.0, cfg.data.fps)
        source = data.DataSource(cfg, bank_lib.MemoryBank(motions, seed=seed))
        train.train_and_evaluate(cfg, workdir, source)
    return loading.load_model(workdir), note


def demo_model(name: str, seed: int = 0) -> tuple[checkpoint.LoadedModel, str]:
    if name == "paper6" and "paper6" not in checkpoint.available_models():
        return fallback_model(seed)
    return loading.load_model(name), f"model: {name}"


def demo_bank(seconds: float, fps: float, seed: int) -> bank_lib.MemoryBank:
    """Ten procedural clips split val / test; the report uses the five test clips (sigma: the stored calibration)."""
    motions = [
        synth.generate(seed * 100 + i, kind, seconds, fps)
        for i, kind in enumerate(DEMO_KINDS + DEMO_KINDS)
    ]
    return bank_lib.MemoryBank(motions, split=(0, 50, 50), seed=seed)


def _evaluate(loaded, bank, *, mode: str, mc: int, seed: int, perturb: str, out: pathlib.Path | None):
    """`evaluate.evaluate_model` on the test clips with the model's stored calibration, as `imupose predict` applies
    it (scale and input-novelty term): the console, metrics.json and every plot show that one sigma. Each case
    keeps one set of uncertainty metrics, at the top level (`stored_metrics`), and says which calibration it is."""
    res, seqs = evaluate.evaluate_model(loaded, bank, "test", mode=mode, mc_samples=mc, perturb=perturb, seed=seed,
                                       sigma_scale=float(loaded.meta.get("sigma_scale", 1.0)), plots=out,
                                       plot_sigma="stored")
    st = res.pop("stored")
    for k in (*evaluate._UNC_KEYS, "sigma_mean_deg"):
        res[k] = st[k]
    res.pop("unscaled", None)
    res.pop("sigma_unscaled_mean_deg", None)
    res["sigma_scale"], res["novelty_alpha"] = st["scale"], st["alpha"]
    res["sigma_scale_source"] = ("stored calibration: scale and input novelty" if st["novelty"] else
                                 "stored sigma scale") + (", per joint" if st.get("joint_scales") else "")
    return res, seqs


def _animation(seqs, loaded, out: pathlib.Path, fps: float, i: int | None = None) -> pathlib.Path:

    i = int(np.argmax([len(m) for m in seqs.mean])) if i is None else i
    sigma = evaluate.stored_sigmas(seqs, loaded)[i]  # as `predict` outputs it, as in the plots
    return viz.animate_prediction(
        seqs.rot[i], seqs.mean[i], sigma, out / "animation.gif", fps=fps,
        output_kind=loaded.config.data.output_kind, title=seqs.names[i],
    )


def real_bank():
    """The shipped held-out Bandai clips (`imupose.io.samples`), all in the test split."""
    from imupose.io import samples

    return bank_lib.MemoryBank(samples.load_sample_motions(), split=(0, 0, 100))


def write_view_files(out, loaded=None, *, seed: int = 0, clip: int = 0) -> dict:
    """`prediction.npz` (as `imupose predict` writes it: clean virtual IMUs of shipped real clip `clip`, MC
    dropout M=20, the stored calibration) and `truth.npz` (that clip in the AMASS layout) for `imupose view`.

    Returns {"prediction": path, "truth": path, "clip": name}.
    """
    from imupose.apps import predict
    from imupose.geometry import root_motion
    from imupose.io import amass
    from imupose.simulation import sensors

    if loaded is None:
        loaded, _ = demo_model("paper6", seed)
    m = real_bank().motion(clip)
    out = pathlib.Path(out)
    ori = np.asarray(sensors.synthesize(m.rot, m.fps).ori, np.float32)
    pred = predict.predict_recording(loaded, ori, m.fps, mc_samples=20, seed=seed)
    pred_path = predict.write_prediction(pred, out / "prediction.npz", info={"demo clip": m.name})
    trans = np.array(m.trans, np.float32)
    trans[:, 1] -= root_motion.floor_height(m.rot, trans)  # the template's legs on the floor, as the prediction's
    truth_path = out / "truth.npz"
    np.savez(truth_path, **amass.arrays_from_motion(m.rot, trans, m.fps))
    return {"prediction": pred_path, "truth": truth_path, "clip": m.name}


def _bandai(loaded, seed: int, out: pathlib.Path, max_clips: int = 24) -> dict:
    """Held-out Bandai clips (test split of the default `imupose prepare` bank), if the data is here."""

    root = pathlib.Path(os.environ.get("IMUPOSE_SHARED_DATA", pathlib.Path.cwd().parent / "shared" / "data"))
    tar = root / "bandai-namco-ds2" / "ds2_bvh.tar.xz"
    if not tar.exists():
        raise InputError(f"--data bandai: {tar} not found (set IMUPOSE_SHARED_DATA to the shared data folder)")
    bank_dir = cache_dir() / "bank-ds2-60"
    _say(f"[demo] preparing the Bandai bank in {bank_dir} (about 2 minutes, once)...")
    bank_lib.prepare([str(tar)], str(bank_dir), fps=float(loaded.config.data.fps), progress=sys.stderr.isatty())
    bank = data.open_bank(bank_dir)
    sub = subsets.limit(bank, max_clips, splits=("val", "test"))
    res, _ = _evaluate(loaded, sub, mode="offline", mc=20, seed=seed, perturb="none", out=out / "bandai")
    res["clips"] = f"{max_clips} clips of the val and test splits, evenly spread over each"
    return res


def _stored_coverage(res: dict) -> tuple[float, float, str]:
    """(1-sigma coverage, mean sigma in degrees, what) under the model's stored calibration, as `predict` applies it."""
    return res["coverage_1sigma"], res["sigma_mean_deg"], res["sigma_scale_source"]


def run_demo(out="imupose-demo", checkpoint="paper6", data=None, seconds: float = 8.0, seed: int = 0) -> dict:
    """Runs the demo and writes the report folder; returns the report dict.

    Steps: a model (the shipped `checkpoint`, or a small stand-in trained on the spot); first real motion: the
    six held-out Bandai clips shipped in the package (`imupose.io.samples`); then, as the off-domain case, ten
    procedural motions (`imupose.simulation.synth`: walk, wave, turn, raise, mixed; the five of the test split), six
    virtual IMUs with sensor noise (2 deg white noise plus impulses), offline (MC dropout M=20) and, on the
    procedural clips, online (window 2.17 s / 0.5 s, i.e. 130/30 frames at 60 Hz, M=4) prediction; metrics, uncertainty plots, a GIF of a real clip
    (prediction and truth on one root, joints by sigma) and `prediction.npz` / `truth.npz` for `imupose view`.
    The coverage printed is under the model's stored calibration, as `imupose predict` gives it.
    """
    t0 = time.time()
    if not seconds > 0:
        raise InputError(f"--seconds: must be positive, got {seconds}")
    if data not in (None, "bandai"):
        raise InputError(f"--data: only 'bandai' is supported, got {data!r}")
    out = pathlib.Path(out)
    loaded, note = demo_model(checkpoint, seed)  # a bad --checkpoint fails before the report folder exists
    out.mkdir(parents=True, exist_ok=True)
    fps = float(loaded.config.data.fps)
    real = real_bank()
    _say(f"[demo] real motion: offline prediction, MC dropout M=20 on the {len(real)} shipped held-out Bandai clips")
    real_res, real_seqs = _evaluate(loaded, real, mode="offline", mc=20, seed=seed, perturb="noise", out=out / "real")
    bank = demo_bank(seconds, fps, seed)
    _say(f"[demo] procedural motion: offline prediction, MC dropout M=20 on {len(bank.split('test'))} clips of "
         f"{seconds:g} s")
    offline, seqs = _evaluate(loaded, bank, mode="offline", mc=20, seed=seed, perturb="noise", out=out / "offline")
    _say("[demo] procedural motion: online prediction, window 2.17 s / 0.5 s, MC dropout M=4")
    online, _ = _evaluate(loaded, bank, mode="online", mc=4, seed=seed, perturb="noise", out=None)
    _say("[demo] animation and the prediction file for `imupose view`")
    first = [k for k, n in enumerate(real_seqs.names) if str(n).endswith(real.names[0])]  # the clip of the view files
    anim = _animation(real_seqs, loaded, out, float(real.fps), i=first[0] if first else 0)
    real_plots, plots = real_res.get("plots", []), offline.get("plots", [])
    view_files = write_view_files(out, loaded, seed=seed, clip=0)
    report = {
        "note": note,
        "model": {"name": loaded.config.name, "hidden": loaded.config.model.hidden,
                  "input": loaded.config.data.input_kind},
        "real": real_res,
        "real_data": f"{len(real)} held-out clips of the Bandai ds2 test split shipped in the package "
                     f"({', '.join(real.names)}), at {real.fps:g} Hz, virtual IMUs with 2 deg noise and impulses",
        "data": f"procedural motion ({', '.join(DEMO_KINDS)}), {seconds:g} s per clip at {fps:g} Hz, "
                "virtual IMUs with 2 deg noise and impulses",
        "offline": offline,
        "online": online,
        "view": {k: str(v) for k, v in view_files.items()},
    }
    if data == "bandai":
        report["bandai"] = _bandai(loaded, seed, out)
    report["seconds"] = time.time() - t0
    fileio.write_text_atomic(out / "metrics.json", fileio.dumps_json(report, indent=2, sort_keys=True, default=float))
    print(f"imupose demo ({report['seconds']:.0f} s): {note}")
    for label, res, says in (
            ("real motion (held-out Bandai clips)", real_res,
             "motion like the model's training data but never seen in training: its errors and coverage should "
             "be near the model card's"),
            ("procedural motion (off-domain)", offline,
             "synthetic motion unlike the training data: expect larger errors; the stored calibration widens "
             "sigma with the input distance, and where the coverage stays below 0.68 it does not widen enough")):
        m = res["mpjae_deg"]
        cov, sig, what = _stored_coverage(res)
        print(f"  {label}, offline: MPJAE distal/tracking/other {m['distal']:.1f} / {m['tracking']:.1f} / "
              f"{m['other']:.1f} deg, mean sigma {sig:.1f} deg, 1-sigma coverage {cov:.2f} ({what})")
        print(f"    {says}")
    mo = online["mpjae_deg"]
    print(f"  procedural motion, online (window 2.17 s / 0.5 s): MPJAE distal/tracking/other {mo['distal']:.1f} / "
          f"{mo['tracking']:.1f} / {mo['other']:.1f} deg")
    if "bandai" in report:
        mb = report["bandai"]["mpjae_deg"]
        print(f"  Bandai held-out MPJAE distal/tracking/other: {mb['distal']:.1f} / {mb['tracking']:.1f} / "
              f"{mb['other']:.1f} deg")
    files = [out / "metrics.json", *real_plots, *plots, anim, view_files["prediction"], view_files["truth"]]
    print(f"report written to {out.resolve()}:")
    for f in files:
        print(f"  {pathlib.Path(f).relative_to(out) if pathlib.Path(f).is_relative_to(out) else f}")
    print(f"  see it in 3D: imupose view {out / 'prediction.npz'} --truth {out / 'truth.npz'}")
    return report
