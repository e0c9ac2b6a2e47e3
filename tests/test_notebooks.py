"""The notebooks run top to bottom (nbclient), on a tiny demo stand-in model trained here first.

Skips when the notebook runner (nbclient, nbformat, ipykernel) is not installed.
"""

import os
import pathlib
import time

import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ("quickstart.ipynb", "uncertainty.ipynb")
# The stand-in the notebooks load when no shipped weights exist, made tiny so the notebooks run in seconds.
TINY_FALLBACK = ("model.dense=16", "model.hidden=8", "data.window=60", "train.max_steps=4", "train.eval_every=4")


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    nbclient = pytest.importorskip("nbclient", reason="notebook runner not installed (pip install nbclient nbformat ipykernel)")
    pytest.importorskip("nbformat", reason="notebook runner not installed (pip install nbclient nbformat ipykernel)")
    pytest.importorskip("ipykernel", reason="notebook kernel not installed (pip install ipykernel)")
    from imupose.apps import demo

    cache = tmp_path_factory.mktemp("nbcache")
    mp = pytest.MonkeyPatch()
    mp.setenv("IMUPOSE_CACHE", str(cache))
    mp.setenv("IMUPOSE_DEMO_FAST", "1")
    mp.setattr(demo, "FALLBACK_OVERRIDES", TINY_FALLBACK)
    mp.setattr(demo, "FALLBACK_SEQUENCES", 8)
    if "paper6" not in demo.checkpoint.available_models():
        demo.fallback_model(0)  # cached in IMUPOSE_CACHE, where the notebook kernels find it
    yield nbclient
    mp.undo()


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(kernel_env, name, tmp_path):
    import nbformat

    path = NOTEBOOKS / name
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), f"{name}: saved with outputs"
    t0 = time.time()
    client = kernel_env.NotebookClient(nb, timeout=300, kernel_name="python3",
                                       resources={"metadata": {"path": str(tmp_path)}})
    client.execute(env=dict(os.environ))
    assert time.time() - t0 < 300
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    assert list((tmp_path / "notebook-output").glob("*.png"))
