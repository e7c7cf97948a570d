"""`sphjax animate`: one GIF frame per snapshot, its particles coloured by the field asked
for (a small synthetic result, no simulation)."""

import os
import stat

import numpy as np
import pytest
from PIL import Image

from sphjax import scenes
from sphjax.cli import main
from sphjax.io import write_result


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    scene, params = scenes.sloshing_tank(rows=3)
    x0 = np.asarray(scene.lattice(), np.float32)
    n, frames = x0.shape[0], 4
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 0.3, frames + 1)[1:]
    snaps = {
        "t": t.astype(np.float32),
        "x": np.stack([x0 + 1e-3 * k for k in range(frames)]),
        "v": rng.normal(size=(frames, n, 2)).astype(np.float32),
        "delta": 1e-3 * rng.random((frames, n)).astype(np.float32),
        "vort": rng.normal(size=(frames, n)).astype(np.float32),
    }
    tr = np.linspace(0.0, 0.3, 31)
    records = {
        "t": tr,
        "elevation": 1e-3 * np.stack([np.sin(tr), np.cos(tr)], axis=1),
        "probe_x": np.asarray([0.01, 0.5]),
    }
    path = tmp_path_factory.mktemp("anim") / "tank.h5"
    write_result(path, scene, params, records=records, snapshots=snaps)
    return path, snaps, float(params.rho0), float(params.c_s)


def _expected_colours(snaps, rho0, c_s, field):
    """The colours each frame must carry: the snapshot's vorticity, or the pressure of its
    density by Tait's law written out, P = ρ0 (c_s²/7)((1 + δ)^7 − 1)."""
    if field == "vorticity":
        return snaps["vort"]
    delta = snaps["delta"].astype(np.float64)
    return rho0 * c_s**2 / 7.0 * ((1.0 + delta) ** 7 - 1.0)


@pytest.mark.parametrize("field", ["vorticity", "pressure"])
def test_gif_has_one_frame_per_snapshot(result, field, capsys, monkeypatch):
    """One frame per snapshot, and the particles of frame k coloured by the field of
    snapshot k (the colour arrays the scatter is given, recorded as it draws)."""
    from matplotlib.collections import Collection, PathCollection

    path, snaps, rho0, c_s = result
    frames = len(snaps["t"])
    drawn = []
    set_array = Collection.set_array

    def record(self, a):
        if isinstance(self, PathCollection):
            drawn.append(np.array(a, np.float64))
        return set_array(self, a)

    monkeypatch.setattr(Collection, "set_array", record)
    assert main(["animate", str(path), "--field", field]) == 0
    expected = _expected_colours(snaps, rho0, c_s, field)
    assert len(drawn) >= frames
    for k, colours in enumerate(drawn[-frames:]):
        np.testing.assert_allclose(
            colours, expected[k], rtol=1e-5, atol=1e-6 * np.abs(expected).max()
        )
    out = path.parent / f"tank-{field}.gif"
    assert capsys.readouterr().out.strip() == str(out)
    with Image.open(out) as im:
        assert im.n_frames == frames
    assert stat.S_IMODE(os.stat(out).st_mode) & 0o044  # readable by others, as a new file
    assert not [f for f in os.listdir(path.parent) if f.startswith(".tmp")]


def test_bad_output_and_missing_ffmpeg_are_refused(result, tmp_path, capsys, monkeypatch):
    path = result[0]
    assert main(["animate", str(path), "--out", str(tmp_path / "a.png")]) == 2
    assert ".gif or .mp4" in capsys.readouterr().err
    from matplotlib import animation

    monkeypatch.setattr(animation.writers, "is_available", lambda name: False)
    assert main(["animate", str(path), "--out", str(tmp_path / "a.mp4")]) == 2
    err = capsys.readouterr().err.strip()
    assert "ffmpeg" in err and "a.gif" in err and "\n" not in err
    assert main(["animate", str(tmp_path / "none.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
