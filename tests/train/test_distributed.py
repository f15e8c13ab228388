"""``--ray``: the same units on a local Ray instance give the same results as here, a dead
worker's unit is retried, an interrupted driver resumes from its checkpoint."""

import json

import pytest
import ray  # noqa: E402 - the distributed extra is part of make test's install

from tests.helpers import run_unicycle
from tests.train import ray_units
from train import certify as certify_mod
from train.distributed import check_ray_options, run_units

TINY = ["--episodes", "12", "--vehicles", "3", "--outside-episodes", "5", "--duration", "4",
        "--quiet"]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    yield
    if ray.is_initialized():
        ray.shutdown()


def _strip(d):
    """certify.json without its content hash and timings."""
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items()
                if k != "sha256" and "time" not in k and "seconds" not in k}
    if isinstance(d, list):
        return [_strip(x) for x in d]
    return d


def test_options_are_checked_before_ray():
    with pytest.raises(ValueError, match="--workers is an option of --ray"):
        check_ray_options(None, 2)
    with pytest.raises(ValueError, match="--ray must be"):
        check_ray_options("  ", None)
    check_ray_options(None, None)


def test_units_run_here_or_on_ray_alike(tmp_path):
    got_here, got_ray = {}, {}
    units = [(k, (k,)) for k in range(6)]
    run_units(units, ray_units.square, got_here.__setitem__)
    run_units(units, ray_units.square, got_ray.__setitem__, ray="local", workers=2)
    assert got_here == got_ray == {k: k * k for k in range(6)}


def test_a_dead_workers_unit_is_retried(tmp_path):
    got = {}
    run_units([(k, (k, str(tmp_path))) for k in range(3)], ray_units.die_once,
              got.__setitem__, ray="local", workers=2)
    assert got == {0: 0, 1: 1, 2: 4}
    assert len(list(tmp_path.glob("*.died"))) == 3  # every unit's first worker died


def test_certify_on_ray_equals_the_local_run_and_resumes(tmp_path, capsys, monkeypatch):
    code, err = run_unicycle(["certify", *TINY, "--out", tmp_path / "here"], capsys)
    assert code == 0, err
    # An interrupted driver: stop after two finished units, then resume on Ray.
    real = certify_mod.run_units

    def stop_after_two(units, fn, on_done, **kw):
        seen = []

        def record(key, result):
            on_done(key, result)
            seen.append(key)
            if len(seen) == 2:
                raise KeyboardInterrupt

        real(units, fn, record, **kw)

    monkeypatch.setattr(certify_mod, "run_units", stop_after_two)
    with pytest.raises(KeyboardInterrupt):
        certify_mod.main([*TINY, "--ray", "local", "--workers", "2",
                          "--out", str(tmp_path / "ray")])
    saved = json.loads((tmp_path / "ray" / "checkpoint.json").read_text())
    assert len(saved["units"]) == 2
    monkeypatch.setattr(certify_mod, "run_units", real)
    code, err = run_unicycle(["certify", *TINY, "--ray", "local", "--workers", "2",
                              "--out", tmp_path / "ray"], capsys)
    assert code == 0, err
    here = json.loads((tmp_path / "here" / "certify.json").read_text())
    there = json.loads((tmp_path / "ray" / "certify.json").read_text())
    assert _strip(here) == _strip(there)
