"""Bad input is refused before any compute, with a message naming the field, value and fix."""

import math

import h5py
import pytest

import sphjax as sj
from sphjax import scenes
from sphjax.cli import main
from sphjax.io import read_result
from sphjax.probes import check_probes
from sphjax.theory import liquid

BLOCK = sj.Block(0.0, 0.0, 0.1, 0.02)


def scene(**kw):
    base = dict(length=0.1, height=0.05, fluid=(BLOCK,), dx=0.005)
    return sj.Scene(**(base | kw))


def tank():
    return scenes.sloshing_tank(length=0.18, depth=0.03, height=0.1, rows=5)


def run_tank(**kw):
    s, p = tank()
    return sj.run(s, p, **({"n_steps": 10} | kw))


CASES = {
    "zero density": (lambda: sj.Params.make(rho0=0.0), r"rho0=0 must be finite and > 0"),
    "negative density": (lambda: sj.Params.make(rho0=-1.0), r"rho0=-1 must be"),
    "negative viscosity": (lambda: sj.Params.make(mu=-0.1), r"mu=-0\.1 must be .*≥ 0"),
    "negative alpha": (lambda: sj.Params.make(alpha=-1.0), r"alpha=-1 must"),
    "zero sound speed": (lambda: sj.Params.make(c_s=0.0), r"c_s=0 must be .*> 0"),
    "negative amplitude": (lambda: sj.Params.make(amplitude=-0.01), r"amplitude=-0\.01"),
    "negative frequency": (lambda: sj.Params.make(omega=-2.0), r"omega=-2 must"),
    "nan parameter": (lambda: sj.Params.make(mu=math.nan), r"mu=nan must be finite"),
    "gravity shape": (lambda: sj.Params.make(gravity=(0.0, -9.81, 0.0)), r"gravity must have"),
    "zero dx": (lambda: scene(dx=0.0), r"dx=0\.0 must be a finite number > 0"),
    "infinite dx": (lambda: scene(dx=math.inf), r"dx=inf must be a finite number"),
    "negative length": (lambda: scene(length=-1.0), r"length=-1\.0 must be"),
    "fill deeper than tank": (
        lambda: scene(fluid=(sj.Block(0.0, 0.0, 0.1, 0.08),)),
        r"fluid block .* lies outside the domain",
    ),
    "lattice does not fit": (lambda: scene(dx=0.003), r"not a whole number of dx .*choose dx"),
    "unknown kernel": (lambda: scene(kernel="cubic"), r"kernel='cubic' is not one of"),
    "unknown wall condition": (lambda: scene(wall_condition="sticky"), r"wall_condition="),
    "unknown viscosity": (lambda: scene(viscosity="sph"), r"viscosity='sph' is not one of"),
    "periodic with side walls": (
        lambda: scene(periodic_x=True),
        r"periodic in x cannot have LEFT or RIGHT walls",
    ),
    "negative skin": (lambda: scene(skin=-0.1), r"skin=-0\.1 must be ≥ 0"),
    "no fluid": (lambda: scene(fluid=()), r"at least one fluid block"),
    "zero viscosity for the Cleary term": (
        lambda: _run_with(mu=0.0),
        r"mu=0.*needs μ > 0 .*viscosity=.none.",
    ),
    "no sway amplitude": (lambda: _run_with(amplitude=0.0), r"amplitude=0.*needs amplitude"),
    "resolution that cannot be stable": (
        lambda: _run_with(mu=1e-4),
        r"cannot be stable .*Use dx ≤ [0-9.e-]+ m",
    ),
    "time step beyond the limit": (
        lambda: run_tank(dt=1.0),
        r"dt=\[?1\.0\]? s exceeds the stable step",
    ),
    "negative time step": (lambda: run_tank(dt=-1e-5), r"dt=\[?-1e-05\]? must be > 0"),
    "negative end time": (lambda: run_tank(n_steps=None, t_end=-1.0), r"t_end=.* must be > 0"),
    "no duration": (lambda: run_tank(n_steps=None), r"give t_end or n_steps"),
    "bad record interval": (lambda: run_tank(record_every=0), r"record_every=0 must be > 0"),
    "dt factor above one": (lambda: run_tank(dt_factor=1.5), r"dt_factor=1\.5 must be in"),
    "probe outside the tank": (
        lambda: check_probes(tank()[0], [0.01, 0.5]),
        r"probe at x = 0\.5 m lies outside",
    ),
    "unknown liquid": (lambda: liquid("honey"), r"unknown liquid 'honey': choose one of"),
}


def _run_with(**changes):
    s, p = tank()
    return sj.run(s, p.replace(**changes), n_steps=10)


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_refused_with_a_message(name):
    make, pattern = CASES[name]
    with pytest.raises(ValueError, match=pattern):
        make()


def test_result_file_from_another_version(tmp_path):
    p = tmp_path / "old.h5"
    with h5py.File(p, "w") as f:
        f.attrs["format_version"] = 0
    with pytest.raises(ValueError, match=r"result format version 0, this sphjax .* reads"):
        read_result(p)


def test_cli_errors_exit_2_with_message(capsys):
    assert main(["run", "--depth", "0.4", "--output", "/nonexistent/x.h5"]) == 2
    assert "fills the tank" in capsys.readouterr().err


@pytest.mark.parametrize(
    "options, says",
    [
        (["--rows", "0"], "--rows 0 must be ≥ 1"),
        (["--periods", "inf"], "--periods inf must be finite"),
        (["--periods", "nan"], "--periods nan must be finite"),
        (["--dx", "inf"], "--dx inf and --depth 0.06 must be finite"),
        (["--alpha", "0"], "alpha=0.0: artificial viscosity needs α > 0"),
        (["--sound-speed-factor", "45", "--liquid", "oil", "--dx", "0.002"], "cannot be stable"),
    ],
)
def test_cli_bad_values_are_refused_without_a_traceback(options, says, capsys):
    """Each is refused before compute (exit 2) by name, value and fix. --sound-speed-factor
    45 raises c_s and with it eq. 7's bound (the library's check, which the CLI uses): oil
    at 2 mm, accepted at the default 20, is then 2.3× below it."""
    assert main(["run", *options, "--output", "/nonexistent/x.h5"]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err


class _Boom:
    """An array-like that raises mid-write, as a Ctrl-C would."""

    def __array__(self, dtype=None, copy=None):
        raise KeyboardInterrupt


def test_interrupted_write_leaves_the_previous_file(tmp_path):
    from sphjax.io import write_result

    s, p = tank()
    out = tmp_path / "r.h5"
    write_result(out, s, p, records={"a": [1.0, 2.0]})
    with pytest.raises(KeyboardInterrupt):
        write_result(out, s, p, records={"a": [3.0], "b": _Boom()})
    assert list(read_result(out)["records"]["a"]) == [1.0, 2.0]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["r.h5"]  # no temporary left
