"""Test configuration: strict JAX promotion rules (as in equinox) and the shared-data location."""

import os
import pathlib

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(os.environ.get("IMUPOSE_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """The read-only shared data folder; skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA} (set IMUPOSE_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture
def x64():
    """float64 for the numerical tests of rotations and encodings."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def fast_compile():
    """Tiny models: XLA's optimisation passes cost more than they save (as flax lm1b's train_test)."""
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)



@pytest.fixture(scope="session")
def content_bank(tmp_path_factory):
    """A small on-disk bank of Bandai-style named procedural clips (tests/helpers/banks.py), made once per
    session (per xdist worker) for the experiment-script tests."""
    from helpers.banks import write_content_bank

    return write_content_bank(tmp_path_factory.mktemp("content-bank"))
