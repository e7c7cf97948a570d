"""Checkpoint and resume: a resumed run ends bit for bit as the uninterrupted one."""

import json

import h5py
import jax.numpy as jnp
import numpy as np
import pytest

import sphjax as sj
from sphjax import scenes


def _obs(scene, params, s):
    return {"ymax": jnp.max(s.x[:, 1])}


class Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def tank():
    return scenes.sloshing_tank(length=0.18, depth=0.03, height=0.1, rows=5, omega_ratio=1.0)


def test_resume_equals_uninterrupted_run_bit_for_bit(tank, tmp_path):
    scene, params = tank
    kw = dict(n_steps=90, chunk_steps=30, record_every=10, observe=_obs)
    ref = sj.run(scene, params, **kw)
    ck = tmp_path / "ck.h5"

    def stop_after_two(done, total):
        if done == 60:
            raise Interrupt

    with pytest.raises(Interrupt):
        sj.run(scene, params, checkpoint=ck, progress=stop_after_two, **kw)
    res = sj.run(scene, params, resume=ck, **kw)
    for name in ("x", "v", "delta", "dvdt", "ddelta", "t", "t_err", "step"):
        np.testing.assert_array_equal(
            np.asarray(getattr(res.state, name)), np.asarray(getattr(ref.state, name)), name
        )
    np.testing.assert_array_equal(res.records["ymax"], ref.records["ymax"])
    np.testing.assert_array_equal(res.records["t"], ref.records["t"])
    assert res.n_rebuilds == ref.n_rebuilds


def test_resume_refuses_other_parameters(tank, tmp_path):
    scene, params = tank
    ck = tmp_path / "ck.h5"
    sj.run(scene, params, n_steps=20, chunk_steps=10, checkpoint=ck)
    with pytest.raises(sj.ConfigError, match="another value of parameter omega"):
        sj.run(scene, params.replace(omega=3.0), n_steps=20, chunk_steps=10, resume=ck)


def test_blow_up_keeps_what_was_recorded_before(tank):
    scene, params = tank
    limit = float(sj.stable_dt(scene, params))
    with pytest.raises(sj.SimulationError) as info:
        sj.run(
            scene,
            params,
            n_steps=2000,
            dt=3 * limit,
            allow_unstable_dt=True,
            chunk_steps=20,
            record_every=10,
            observe=_obs,
        )
    res = info.value.result
    assert res is not None and res.n_steps > 0
    assert res.records["ymax"].shape[0] == res.n_steps // 10
    assert np.all(np.isfinite(res.records["ymax"]))


def test_checkpoint_of_the_earlier_layout_resumes(tank, tmp_path):
    """A checkpoint in the layout of earlier versions (the list's static fields at the top of
    the metadata, no band-overflow flag) resumes as one of the present layout."""
    scene, params = tank
    kw = dict(n_steps=90, chunk_steps=30, record_every=10, observe=_obs)
    ck = tmp_path / "ck.h5"

    def stop_after_two(done, total):
        if done == 60:
            raise Interrupt

    with pytest.raises(Interrupt):
        sj.run(scene, params, checkpoint=ck, progress=stop_after_two, **kw)
    ref = sj.run(scene, params, resume=ck, **kw)
    with h5py.File(ck, "r+") as f:
        meta = json.loads(f.attrs["meta"])
        meta.update(meta.pop("nbrs"))
        del meta["state"]
        f.attrs["meta"] = json.dumps(meta)
        del f["arrays/nbrs/band_need"]
    res = sj.run(scene, params, resume=ck, **kw)
    assert res.neighbours.band_capacity == ref.neighbours.band_capacity
    np.testing.assert_array_equal(np.asarray(res.state.x), np.asarray(ref.state.x))
    np.testing.assert_array_equal(res.records["ymax"], ref.records["ymax"])
