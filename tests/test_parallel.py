"""Data-parallel training: one sharded step on 2 (forced host) devices equals the single-device step."""

import os
import subprocess
import sys
import textwrap

import pytest

_SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    from imupose.core import configs
    from imupose.training import parallel, state as state_lib, step as step_lib
    from imupose.data.batch import Batch

    assert jax.device_count() == 2, jax.devices()
    cfg = configs.get_config("tiny")
    m = cfg.model
    rng = np.random.default_rng(0)
    b, t = cfg.train.batch_size, 20
    batch = Batch(
        x=jnp.asarray(rng.standard_normal((b, t, m.input_dim)), jnp.float32),
        y=jnp.asarray(0.3 * rng.standard_normal((b, t, m.output_dim)), jnp.float32),
        mask=jnp.asarray(np.arange(t)[None, :] < np.array([[t], [t - 3], [t], [t - 7]]), jnp.float32),
        aux=jnp.zeros((b, t, 0), jnp.float32),
    )
    key = jax.random.key(7)
    state = state_lib.create_train_state(jax.random.key(0), cfg)
    one, m1 = jax.jit(step_lib.train_step)(state, batch, key)
    assert parallel.use_data_parallel(b)
    step = parallel.train_step_for(b)
    two, m2 = step(state, batch, key)
    assert len(two.params["dense"]["kernel"].sharding.device_set) == 2
    assert abs(float(m1["loss"]) - float(m2["loss"])) <= 1e-5 * max(1.0, abs(float(m1["loss"]))), (m1, m2)
    diff = max(float(jnp.max(jnp.abs(a - c))) for a, c in zip(jax.tree.leaves(one.params), jax.tree.leaves(two.params)))
    assert diff <= 1e-5, diff
    assert not parallel.use_data_parallel(3)
    print("OK", float(m1["loss"]), float(m2["loss"]), diff)
    """
)


@pytest.mark.slow
def test_two_devices_match_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    env.pop("IMUPOSE_DATA_PARALLEL", None)
    r = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True,
                       timeout=300, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "OK" in r.stdout
