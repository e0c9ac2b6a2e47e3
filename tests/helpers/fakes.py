"""Stand-ins for library objects in the tests."""

import jax
import jax.numpy as jnp
import numpy as np

from imupose.data.batch import Batch, RawBatch


class FakeSource:
    """A DataSource with random, learnable data: y is a fixed smooth function of x."""

    def __init__(self, cfg, n_train=5, n_val=2, seed=0):
        self.cfg = cfg
        b, t, d, o = cfg.train.batch_size, cfg.data.window, cfg.model.input_dim, cfg.model.output_dim
        rng = np.random.default_rng(seed)
        self.d, self.o = d, o
        self.w = rng.normal(size=(d, o)).astype(np.float32) / np.sqrt(d)
        # RawBatch.rot carries the inputs here (the fake make_batch ignores rotations' meaning).
        self.train = [
            RawBatch(rot=rng.normal(size=(b, t, 24, 3, 3)).astype(np.float32), mask=self._mask(rng, b, t))
            for _ in range(n_train)
        ]
        self.val = [self._batch(None, RawBatch(
            rot=rng.normal(size=(b, t, 24, 3, 3)).astype(np.float32), mask=self._mask(rng, b, t)))
            for _ in range(n_val)]

    @staticmethod
    def _mask(rng, b, t):
        lengths = rng.integers(t // 2, t + 1, size=b)
        return (np.arange(t)[None] < lengths[:, None]).astype(np.float32)

    def num_train_batches(self):
        return len(self.train)

    def train_epoch(self, epoch, start=0):
        order = np.random.default_rng([self.cfg.train.seed, epoch]).permutation(len(self.train))
        for i in order[start:]:
            yield self.train[i]

    def _batch(self, key, raw):
        b, t = raw.mask.shape
        x = jnp.asarray(raw.rot.reshape(b, t, -1)[..., : self.d]) * 0.5
        if key is not None:
            x = x + 0.01 * jax.random.normal(key, x.shape)
        y = jnp.sin(x @ jnp.asarray(self.w))
        m = jnp.asarray(raw.mask)
        return Batch(x=x * m[..., None], y=y * m[..., None], mask=m, aux=jnp.zeros((b, t, 0), jnp.float32))

    def make_batch(self, key, raw, *, augment):
        return self._batch(key if augment else None, raw)

    def val_batches(self):
        return self.val
