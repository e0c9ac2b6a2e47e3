"""Per-set metrics of a two-set bank (`evaluate.per_dataset_metrics`, used by the model card and
`experiments/compare_models.py`) are each set's own metrics, ds2 first, with the stored calibration."""

import types

import numpy as np

from imupose.data import subsets
from imupose.evaluation import evaluate
from imupose.geometry import rotations_np, skeleton


def _seqs(names, rng):
    def one(t, offset):
        y = rng.normal(0, 0.3, (t, 45)).astype(np.float32)
        mean = (y + offset + rng.normal(0, 0.05, y.shape)).astype(np.float32)
        sig = rng.uniform(0.03, 0.08, y.shape).astype(np.float32)
        rot = np.broadcast_to(np.eye(3, dtype=np.float32), (t, 24, 3, 3)).copy()
        rot[:, list(skeleton.PREDICTED_JOINTS)] = rotations_np.axis_angle_to_matrix(y.reshape(t, 15, 3))
        return mean, sig, sig, sig, y, rot, rng.normal(size=(t, 30)).astype(np.float32)

    # ds1 clips are far worse than ds2 ones, so a mix-up of the subsets shows in the numbers
    parts = [one(40 + 3 * i, 0.2 if subsets.dataset_of(n) == "dataset-1" else 0.0) for i, n in enumerate(names)]
    return evaluate.Sequences(list(names), *map(list, zip(*parts)))


def test_datasets_in_orders_ds2_first():
    assert subsets.datasets_in(["dataset-1_bow_x_001", "dataset-2_walk_x_001", "dataset-3_a_b"]) == [
        "dataset-2", "dataset-1", "dataset-3"]
    assert subsets.datasets_in(["walk01.bvh", "x"]) == []


def test_per_dataset_metrics_are_each_sets_own():
    names = ["dataset-1_bow_a_001", "dataset-2_walk_a_001", "dataset-2_run_b_002", "dataset-1_dash_c_003"]
    seqs = _seqs(names, np.random.default_rng(0))
    model = types.SimpleNamespace(params={}, meta={"sigma_scale": 2.0})
    per = evaluate.per_dataset_metrics(seqs, model, output_kind="expmap", fps=30.0, sigma_scale=2.0)
    assert list(per) == ["dataset-2", "dataset-1"]
    for ds, keep in (("dataset-2", [1, 2]), ("dataset-1", [0, 3])):
        own = evaluate.compute_metrics(evaluate.select(seqs, keep), output_kind="expmap", fps=30.0, sigma_scale=2.0)
        assert per[ds]["sequences"] == 2 and per[ds]["frames"] == own["frames"]
        assert per[ds]["mpjae_deg"] == own["mpjae_deg"]
        # stored calibration = the model's scale 2.0 (no novelty term): the same coverage as scaling by 2.0
        assert per[ds]["stored"]["scale"] == 2.0
        assert abs(per[ds]["stored"]["coverage_1sigma"] - own["coverage_1sigma"]) < 1e-9
    assert per["dataset-1"]["mpjae_deg"]["other"] > 2 * per["dataset-2"]["mpjae_deg"]["other"]
    assert evaluate.per_dataset_metrics(evaluate.select(seqs, []), model, output_kind="expmap", fps=30.0) == {}
