"""The persistent compilation cache: a second process loads what the first compiled."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from sphjax import compile_cache

CHILD = """
import json, jax, jax.numpy as jnp
from sphjax import compile_cache
events = []
jax.monitoring.register_event_listener(lambda e, **_: events.append(e))
jnp.zeros(2).block_until_ready()  # a compilation before enable(): the decision is reset
where = compile_cache.enable()
f = jax.jit(lambda x: jnp.sin(x) * 2.5 + jnp.cos(x) ** 3)
f(jnp.arange(7.0)).block_until_ready()
print(json.dumps({"where": None if where is None else str(where),
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses")}))
"""


def _child(env):
    full = dict(os.environ, **env)
    out = subprocess.run(
        [sys.executable, "-c", CHILD], env=full, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_the_first_ones_programs(tmp_path):
    env = {compile_cache.ENV: str(tmp_path / "xla")}
    first = _child(env)
    assert first["where"] == str(tmp_path / "xla")
    assert first["hits"] == 0 and first["misses"] >= 1
    assert any((tmp_path / "xla").iterdir())
    second = _child(env)
    assert second["hits"] >= 1 and second["misses"] == 0


def test_off_disables_it(tmp_path):
    out = _child({compile_cache.ENV: "off", "XDG_CACHE_HOME": str(tmp_path)})
    assert out["where"] is None and out["hits"] == 0 and out["misses"] == 0
    assert not (tmp_path / "sphjax").exists()


@pytest.mark.parametrize(
    "env, expected",
    [
        ({"SPHJAX_COMPILE_CACHE": "~/c"}, os.path.expanduser("~/c")),
        ({"SPHJAX_COMPILE_CACHE": "OFF"}, None),
        ({"XDG_CACHE_HOME": "/x"}, "/x/sphjax/xla"),
    ],
)
def test_the_directory_follows_the_environment(monkeypatch, env, expected):
    monkeypatch.delenv("SPHJAX_COMPILE_CACHE", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    got = compile_cache.cache_dir()
    assert (None if got is None else str(got)) == expected
