"""Stochastic depth: DINO's drop_path, its per-block rates, and vit.VisionTransformer with drop_path_rate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vitjax import drop_path, vit

CFG = vit.ViTConfig(depth=2, dim=24, num_heads=2, mlp_dim=48, pos_grid=2)


def test_drop_path_zeroes_whole_samples_and_rescales():
    x = jnp.ones((4000, 3, 2))
    y = np.asarray(drop_path.drop_path(x, 0.25, jax.random.key(0)))
    per_sample = y.reshape(4000, -1)
    assert set(np.unique(per_sample)) == {0.0, np.float32(1 / 0.75)}
    assert (per_sample.min(1) == per_sample.max(1)).all()  # one draw per sample
    assert abs((per_sample[:, 0] == 0).mean() - 0.25) < 0.03
    assert drop_path.drop_path(x, 0.0, None) is x


def test_block_rates_follow_dino_decay_rule():
    assert drop_path.block_rates(0.1, 3) == pytest.approx((0.0, 0.05, 0.1))
    assert drop_path.block_rates(0.1, 1) == (0.0,)  # torch.linspace(0, r, 1) is [0]


def test_drop_path_keeps_the_vit_param_tree_and_is_a_function_of_the_key():
    images = jax.random.normal(jax.random.key(1), (4, 16, 24, 3))  # a 2x3 grid: pos_embed interpolated
    params = vit.init(jax.random.key(0), CFG)
    student = vit.VisionTransformer(CFG, drop_path_rate=0.0)
    init = jax.eval_shape(lambda: student.init(jax.random.key(0), images[:, :8, :8])["params"])
    assert jax.tree.structure(init) == jax.tree.structure(params)  # one param tree for student and teacher
    dropped = vit.VisionTransformer(CFG, drop_path_rate=0.5)
    init = jax.eval_shape(lambda: dropped.init({"params": jax.random.key(0), drop_path.RNG: jax.random.key(1)},
                                               images[:, :8, :8])["params"])
    assert jax.tree.structure(init) == jax.tree.structure(params)

    @jax.jit
    def outputs(p, x):
        with_keys = [dropped.apply({"params": p}, x, rngs={drop_path.RNG: jax.random.key(k)}) for k in (2, 2, 3)]
        return student.apply({"params": p}, x), vit.VisionTransformer(CFG).apply({"params": p}, x), with_keys

    plain, reference, (a, b, c) = outputs(params, images)
    np.testing.assert_array_equal(plain, reference)
    np.testing.assert_array_equal(a, b)  # a pure function of the key
    assert not np.allclose(a, c)
