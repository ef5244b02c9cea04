"""Tests for srcp_jax.agents.replay: ring wraparound, uniform sampling over filled slots only, jit
and vmap, checkpoint round trips (orbax and np.savez), and the host-side numpy buffer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from srcp_jax.agents.replay import (
    HostReplay,
    ReplayBuffer,
    Transition,
    example_transition,
    replay_init,
    replay_insert,
    replay_sample,
)

OBS, ACT = 3, 2


def numbered(start, n):
    """Transitions whose every field encodes its index i (obs = i, reward = i, ...)."""
    i = np.arange(start, start + n, dtype=np.float32)
    return Transition(
        obs=jnp.asarray(np.repeat(i[:, None], OBS, 1)),
        action_u=jnp.asarray(np.repeat(i[:, None], ACT, 1) / 1000.0),
        reward=jnp.asarray(i),
        next_obs=jnp.asarray(np.repeat(i[:, None], OBS, 1) + 0.5),
        terminal=jnp.asarray(i % 2),
        truncated=jnp.asarray(i % 3 == 0, jnp.float32),
    )


insert = jax.jit(replay_insert)
sample = jax.jit(replay_sample, static_argnums=2)


def test_init_layout_and_explicit_capacity():
    buf = replay_init(7, example_transition(OBS, ACT))
    assert buf.capacity == 7 and int(buf.size) == 0 and int(buf.insert_pos) == 0
    assert buf.data.obs.shape == (7, OBS) and buf.data.reward.shape == (7,)
    assert buf.data.obs.dtype == jnp.float32 and buf.size.dtype == jnp.int32
    with pytest.raises(ValueError):
        replay_init(0, example_transition(OBS, ACT))


def test_ring_wraparound_with_batch_inserts():
    buf = replay_init(5, example_transition(OBS, ACT))
    buf = insert(buf, numbered(0, 3))
    assert int(buf.size) == 3 and int(buf.insert_pos) == 3
    buf = insert(buf, numbered(3, 4))  # items 3, 4 fill slots 3, 4; items 5, 6 overwrite slots 0, 1
    assert int(buf.size) == 5 and int(buf.insert_pos) == 2
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(buf.data.obs[:, 0]), [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(buf.data.terminal), [1, 0, 0, 1, 0])
    buf = insert(buf, numbered(7, 5))  # a full-capacity batch from slot 2 on
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [10, 11, 7, 8, 9])
    assert int(buf.insert_pos) == 2
    with pytest.raises(ValueError):
        replay_insert(buf, numbered(0, 6))


@pytest.mark.slow
def test_sampling_uniform_over_filled_slots_only():
    buf = replay_init(100, example_transition(OBS, ACT))
    buf = insert(buf, numbered(0, 10))
    batch = sample(buf, jax.random.PRNGKey(0), 20_000)
    idx = np.asarray(batch.reward).astype(int)
    assert idx.min() >= 0 and idx.max() <= 9  # never an empty slot
    np.testing.assert_array_equal(np.asarray(batch.obs[:, 0]), idx)  # fields stay aligned
    np.testing.assert_array_equal(np.asarray(batch.next_obs[:, 1]), idx + 0.5)
    counts = np.bincount(idx, minlength=10)
    assert stats.chisquare(counts).pvalue > 1e-3
    # after wraparound every slot is filled and eligible
    buf = insert(buf, numbered(10, 95))
    idx = np.asarray(sample(buf, jax.random.PRNGKey(1), 20_000).reward).astype(int)
    assert set(np.unique(idx)) == set(range(5, 105))
    # deterministic under the key
    a = sample(buf, jax.random.PRNGKey(2), 16)
    b = sample(buf, jax.random.PRNGKey(2), 16)
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))


@pytest.mark.slow
def test_vmap_one_buffer_per_seed():
    ex = example_transition(OBS, ACT)
    bufs = jax.vmap(lambda _: replay_init(8, ex))(jnp.arange(2))
    assert bufs.data.obs.shape == (2, 8, OBS)
    batches = jax.tree.map(lambda a, b: jnp.stack([a, b]), numbered(0, 3), numbered(100, 3))
    bufs = jax.jit(jax.vmap(replay_insert))(bufs, batches)
    np.testing.assert_array_equal(np.asarray(bufs.size), [3, 3])
    out = jax.jit(jax.vmap(replay_sample, in_axes=(0, 0, None)), static_argnums=2)(
        bufs, jax.random.split(jax.random.PRNGKey(0), 2), 64
    )
    r = np.asarray(out.reward)
    assert r.shape == (2, 64) and r[0].max() <= 2 and r[1].min() >= 100 and r[1].max() <= 102


@pytest.mark.slow
def test_checkpoint_roundtrip_orbax_and_npz(tmp_path):
    import orbax.checkpoint as ocp

    buf = insert(insert(replay_init(6, example_transition(OBS, ACT)), numbered(0, 4)), numbered(4, 4))
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(tmp_path / "replay", buf)
    ckpt.wait_until_finished()
    restored = ckpt.restore(tmp_path / "replay", jax.tree.map(ocp.utils.to_shape_dtype_struct, buf))
    assert isinstance(restored, ReplayBuffer) and restored.capacity == 6
    for x, y in zip(jax.tree.leaves(buf), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # plain numpy round trip of the leaves
    leaves, treedef = jax.tree.flatten(buf)
    np.savez(tmp_path / "replay.npz", *[np.asarray(x) for x in leaves])
    with np.load(tmp_path / "replay.npz") as f:
        again = jax.tree.unflatten(treedef, [jnp.asarray(f[f"arr_{i}"]) for i in range(len(leaves))])
    k = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(np.asarray(sample(buf, k, 32).obs), np.asarray(sample(again, k, 32).obs))


def test_host_replay(tmp_path):
    host = HostReplay(4, OBS, ACT)
    with pytest.raises(ValueError):
        host.sample(np.random.default_rng(0), 1)
    single = jax.tree.map(lambda x: np.asarray(x[0]), numbered(0, 1))
    host.add(single)
    host.add(numbered(1, 2))
    assert len(host) == 3 and host.insert_pos == 3
    host.add(numbered(3, 3))  # wraps: slots hold 4, 5, 2, 3
    np.testing.assert_array_equal(host.data["reward"], [4, 5, 2, 3])
    assert len(host) == 4 and host.insert_pos == 2
    batch = host.sample(np.random.default_rng(0), 1000)
    assert set(np.unique(batch.reward)) == {2.0, 3.0, 4.0, 5.0}
    np.testing.assert_array_equal(batch.obs[:, 0], batch.reward)
    host.save(tmp_path / "host.npz")
    loaded = HostReplay.load(tmp_path / "host.npz")
    assert (loaded.capacity, loaded.size, loaded.insert_pos) == (4, 4, 2)
    np.testing.assert_array_equal(loaded.data["next_obs"], host.data["next_obs"])
    dev = loaded.to_device()
    assert dev.capacity == 4 and int(dev.size) == 4 and int(dev.insert_pos) == 2
    np.testing.assert_array_equal(np.asarray(dev.data.reward), host.data["reward"])
    # the device buffer continues the same ring
    dev = insert(dev, numbered(6, 1))
    np.testing.assert_array_equal(np.asarray(dev.data.reward), [4, 5, 6, 3])
