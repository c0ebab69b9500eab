"""The CLI's persistent compilation cache: entries in the user cache folder, reused by a second
run, none with the opt-out; the library alone never turns it on."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

import jgranular as jg
from jgranular._cache import default_cache_dir

ROOT = Path(__file__).resolve().parents[1]
SIMULATE = ["-m", "jgranular", "simulate", "--n", "20", "--dt", "0.1", "--t-final", "0.5"]


def _env(tmp_path, **extra):
    env = {k: v for k, v in os.environ.items()
           if k not in ("JGRANULAR_NO_CACHE", "JGRANULAR_CACHE_DIR", "XDG_CACHE_HOME",
                        "JAX_COMPILATION_CACHE_DIR")}
    env.update(HOME=str(tmp_path / "home"), JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.update(extra)
    return env


def _run(args, env, cwd):
    r = subprocess.run([sys.executable, *args], env=env, cwd=cwd, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]


def _entries(folder):
    return sorted(p.name for p in folder.rglob("*") if p.is_file()) if folder.exists() else []


@pytest.mark.slow
def test_cli_fills_the_cache_and_reuses_it(tmp_path):
    env = _env(tmp_path, XDG_CACHE_HOME=str(tmp_path / "xdg"))
    folder = tmp_path / "xdg" / "jgranular" / "jax"
    _run([*SIMULATE, "--out", str(tmp_path / "a.npz")], env, tmp_path)
    first = _entries(folder)
    assert first, "no compilation cache entries after a CLI run"
    assert not (tmp_path / "home" / ".cache").exists()  # XDG_CACHE_HOME wins over HOME
    _run([*SIMULATE, "--out", str(tmp_path / "b.npz")], env, tmp_path)
    assert _entries(folder) == first  # the same programs: all loaded, none written anew


@pytest.mark.slow
def test_opt_out_leaves_no_cache(tmp_path):
    env = _env(tmp_path, JGRANULAR_NO_CACHE="1")
    _run([*SIMULATE, "--out", str(tmp_path / "a.npz")], env, tmp_path)
    assert (tmp_path / "a.npz").exists()
    assert _entries(tmp_path / "home") == []


def test_library_does_not_enable_the_cache():
    # this process imported jgranular and (conftest) only set JGRANULAR_NO_CACHE for the CLI
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        pytest.skip("the user's environment sets a JAX cache folder")
    jg.simulate(jg.two_blocks(20), jg.ZeroForce(), 0.5, 0.1)
    assert jax.config.jax_compilation_cache_dir is None


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("JGRANULAR_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / ".cache" / "jgranular" / "jax"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert default_cache_dir() == tmp_path / "x" / "jgranular" / "jax"
    monkeypatch.setenv("JGRANULAR_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
