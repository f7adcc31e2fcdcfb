"""Checkpoints: round trip, refusal of a checkpoint that does not fit, atomic JSON."""

import jax
import numpy as np
import pytest

from srlar_jax import checkpoint
from srlar_jax.sac import SACConfig, make_sac


def test_round_trip_and_shape_mismatch(tmp_path):
    sac = make_sac(5, 2, SACConfig(policy_hidden=(8,), critic_hidden=(8,)))
    state = sac.init(jax.random.PRNGKey(0))
    checkpoint.save_pytree(tmp_path / "ck", state)
    back = checkpoint.restore_pytree(tmp_path / "ck", state)
    jax.tree.map(np.testing.assert_array_equal, back, state)
    with pytest.raises(checkpoint.CheckpointError, match="already exists"):
        checkpoint.save_pytree(tmp_path / "ck", state)

    other = make_sac(5, 2, SACConfig(policy_hidden=(16,), critic_hidden=(8,)))
    with pytest.raises(checkpoint.CheckpointError,
                       match=r"checkpoint has shape \(5, 8\), config expects \(5, 16\)"):
        checkpoint.restore_pytree(tmp_path / "ck", other.init(jax.random.PRNGKey(0)))
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.restore_pytree(tmp_path / "missing", state)


def test_anchor_set_round_trip_and_misfit(tmp_path):
    from srlar_jax.retrain import AnchorSet

    k = jax.random.split(jax.random.PRNGKey(0), 3)
    a = AnchorSet(jax.random.normal(k[0], (10, 5)), jax.random.normal(k[1], (10, 2)),
                  jax.random.normal(k[2], (10,)))
    assert checkpoint.load_anchor_set(tmp_path, 5, 2) is None  # none saved: collect instead
    checkpoint.save_anchor_set(tmp_path, a)
    jax.tree.map(np.testing.assert_array_equal, checkpoint.load_anchor_set(tmp_path, 5, 2), a)
    with pytest.raises(checkpoint.CheckpointError, match=r"obs: checkpoint has shape \(10, 5\)"):
        checkpoint.load_anchor_set(tmp_path, 6, 2)


def test_write_json_is_whole_or_absent(tmp_path):
    checkpoint.write_json(tmp_path / "a.json", {"x": 1})
    loop = {}
    loop["self"] = loop
    with pytest.raises(ValueError, match="Circular"):  # fails half-way through the dump
        checkpoint.write_json(tmp_path / "a.json", {"x": 2, "loop": loop})
    assert (tmp_path / "a.json").read_text().strip() == '{\n  "x": 1\n}'
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_arrays_without_elements_round_trip(tmp_path):
    # MJX states hold some (e.g. `act` of a model without activations); orbax cannot store them.
    tree = {"a": np.arange(3.0, dtype=np.float32), "empty": np.zeros((4, 0), np.float32)}
    checkpoint.save_pytree(tmp_path / "ck", tree)
    back = checkpoint.restore_pytree(tmp_path / "ck", tree)
    assert back["empty"].shape == (4, 0)
    np.testing.assert_array_equal(back["a"], tree["a"])


@pytest.mark.parametrize("damage", ["truncate", "garble", "drop_metadata"])
def test_corrupt_checkpoint_is_refused_with_a_clear_error(tmp_path, damage):
    tree = {"w": np.arange(1000.0, dtype=np.float32)}
    checkpoint.save_pytree(tmp_path / "ck", tree)
    files = [p for p in (tmp_path / "ck").rglob("*") if p.is_file()]
    for p in files:
        if damage == "truncate":
            p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 3])
        elif damage == "garble":
            p.write_bytes(b"\x00garbage" * 7)
        elif p.name.startswith("_") or "METADATA" in p.name or p.suffix == ".ocdbt":
            p.unlink()
    with pytest.raises(checkpoint.CheckpointError, match=r"cannot (read|restore) checkpoint|does not fit"):
        checkpoint.restore_pytree(tmp_path / "ck", tree)
