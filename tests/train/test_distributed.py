"""``--ray``: the same units on a local Ray instance give the same results as here, a dead
worker's unit is retried, an interrupted driver resumes from its checkpoint."""

import json

import pytest
import ray  # noqa: E402 - the distributed extra is part of make test's install

from tests.helpers import run_unicycle
from tests.train import ray_units
from unicycle_env.train import certify as certify_mod
from unicycle_env.train._args import INTERRUPTED
from unicycle_env.train.distributed import check_ray_options, run_units

pytestmark = pytest.mark.ray  # starts a Ray instance (tens of seconds)

TINY = ["--episodes", "12", "--vehicles", "3", "--outside-episodes", "5",
        "--neighbour-episodes", "0", "--duration", "4",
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


def _stop_after_two(run_units):
    """``run_units`` of a driver interrupted (Ctrl-C) once two units are recorded."""
    def stopping(units, fn, on_done, **kw):
        seen = []

        def record(key, result):
            on_done(key, result)
            seen.append(key)
            if len(seen) == 2:
                raise KeyboardInterrupt

        run_units(units, fn, record, **kw)

    return stopping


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
    monkeypatch.setattr(certify_mod, "run_units", _stop_after_two(real))
    assert certify_mod.main([*TINY, "--ray", "local", "--workers", "2",
                             "--out", str(tmp_path / "ray")]) == INTERRUPTED
    saved = json.loads((tmp_path / "ray" / "checkpoint.json").read_text())
    assert len(saved["units"]) == 2
    monkeypatch.setattr(certify_mod, "run_units", real)
    code, err = run_unicycle(["certify", *TINY, "--ray", "local", "--workers", "2",
                              "--out", tmp_path / "ray"], capsys)
    assert code == 0, err
    here = json.loads((tmp_path / "here" / "certify.json").read_text())
    there = json.loads((tmp_path / "ray" / "certify.json").read_text())
    assert _strip(here) == _strip(there)


# --- eval and compare: units of filter × batch ------------------------------------------------
EVAL = ["--scenario", "crossing", "--episodes", "6", "--batch", "2", "--max-steps", "30",
        "--shield", "both", "--quiet"]


def _summary(path):
    """summary.json/compare.json without its content hash and the measured step times."""
    d = json.loads(path.read_text())
    d.pop("sha256")
    for r in d["runs"]:
        r.pop("step_time_us")
    return d


def test_a_batch_played_alone_equals_the_same_batch_of_a_whole_run():
    """A unit's rows depend on the seed and its index alone — the random policy too, which is
    reseeded per batch instead of drawing on from the batches before."""
    from unicycle_env.train import evaluate as ev

    args = ev.EvalArgs(policy="random", scenario="crossing", episodes=6, batch=2, max_steps=30)
    spec = ev.unit_spec(args)
    whole = [r for c in range(3) for r in ev.run_unit(spec, "none", c)["rows"]]
    ev._UNIT_SETUP.clear()  # a fresh process: nothing loaded
    alone = json.dumps(ev.run_unit(spec, "none", 2)["rows"])  # NaN-aware equality
    assert alone == json.dumps([r for r in whole if r["episode"] in (4, 5)])
    assert alone != json.dumps([{**r, "episode": r["episode"] + 2} for r in whole
                                if r["episode"] in (2, 3)])  # the batches differ


def test_eval_on_ray_equals_the_local_run_and_resumes(tmp_path, capsys, monkeypatch):
    from unicycle_env.train import evaluate as ev

    code, err = run_unicycle(["eval", "--policy", "random", *EVAL, "--out", tmp_path / "here"],
                             capsys)
    assert code == 0, err
    # Interrupted here after two units, resumed on Ray.
    real = ev.run_units
    monkeypatch.setattr(ev, "run_units", _stop_after_two(real))
    assert ev.main(["--policy", "random", *EVAL, "--out", str(tmp_path / "ray")]) == INTERRUPTED
    saved = json.loads((tmp_path / "ray" / "checkpoint.json").read_text())
    assert sum(len(s["batches"]) for s in saved["runs"].values()) == 2
    monkeypatch.setattr(ev, "run_units", real)
    code, err = run_unicycle(["eval", "--policy", "random", *EVAL[:-1], "--ray", "local",
                              "--workers", "2", "--out", tmp_path / "ray"], capsys)
    assert code == 0, err
    # one bar counts the episodes of all units: the 4 done before, then each unit's 2
    assert "eval on Ray: 4/12 episodes" in err and "eval on Ray: 12/12 episodes" in err
    assert _summary(tmp_path / "here" / "summary.json") == \
        _summary(tmp_path / "ray" / "summary.json")
    assert (tmp_path / "here" / "episodes.csv").read_bytes() == \
        (tmp_path / "ray" / "episodes.csv").read_bytes()
    # --ray/--workers say where, not what: not recorded
    assert "ray" not in json.loads((tmp_path / "ray" / "summary.json").read_text())["args"]


def test_compare_on_ray_equals_the_local_comparison(tmp_path, capsys):
    opts = ["--policies", "tracking,random", "--scenarios", "crossing", "--episodes", "4",
            "--batch", "2", "--max-steps", "30", "--quiet"]
    code, err = run_unicycle(["compare", *opts, "--out", tmp_path / "here"], capsys)
    assert code == 0, err
    code, err = run_unicycle(["compare", *opts, "--ray", "local", "--workers", "2",
                              "--out", tmp_path / "ray"], capsys)
    assert code == 0, err
    assert _summary(tmp_path / "here" / "compare.json") == \
        _summary(tmp_path / "ray" / "compare.json")
    assert (tmp_path / "here" / "compare.csv").read_text().count("\n") == 5  # 2 × 2 runs


@pytest.mark.parametrize("command", ["eval", "compare"])
def test_workers_without_ray_is_an_error_before_any_work(tmp_path, capsys, command):
    code, err = run_unicycle([command, "--workers", "2", "--out", tmp_path / "x"], capsys)
    assert code == 2 and "--workers is an option of --ray" in err
    assert not (tmp_path / "x").exists()


def test_workers_load_the_kernels_from_the_cache():
    """A Ray worker (a fresh process) compiles no kernel the driver's machine compiled."""
    from unicycle_env.world import kernels as _accel

    if not _accel.enabled():
        pytest.skip("the compiled kernels are off")
    ray_units.kernel_misses()  # here: compiled at most once, then on disk
    got = {}
    run_units([(0, ())], ray_units.kernel_misses, got.__setitem__, ray="local", workers=2)
    assert got[0] == {"run": 0}
