"""Golden trajectories: the world's physics, shield and sensing as they were when the files
in ``tests/data/golden/`` were made, on both backends, to 1e-9.

Each golden is a rollout of :func:`make_golden.rollout` (tracking law (10) for every vehicle,
the scenario's shields, ``default_rng(0)``): the five paper scenarios, a four-vehicle crossing
with every sensing error source (delay, disc and Gaussian noise, quantisation, dropouts), and
the intruder (random resets, a scripted mover, a partial reset mid-stream). A failure here
means the trajectories changed: a refactor that should not change them has a bug; an
intentional physics change regenerates them (see ``tests/data/golden/make_golden.py``).
"""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from unicycle_env.world import kernels as _accel

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden"
_spec = importlib.util.spec_from_file_location("golden_make_golden", GOLDEN / "make_golden.py")
make_golden = sys.modules.setdefault(_spec.name, importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(make_golden)  # registered first: its dataclass looks itself up

RTOL = ATOL = 1e-9


@pytest.fixture(params=["compiled", "numpy"])
def backend(request, monkeypatch):
    if request.param == "compiled" and _accel.numba is None:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(_accel, "BACKEND", "auto" if request.param == "compiled" else "numpy")
    assert _accel.enabled() == (request.param == "compiled")
    return request.param


def _load(case):
    with np.load(make_golden.path(case)) as z:
        data = {k: z[k] for k in z.files}
    return json.loads(str(data.pop("meta"))), data


def _first_mismatch(key, got, want, sampled):
    """Where ``got`` first leaves ``want``: the control step for per-step arrays."""
    bad = ~np.isclose(got, want, rtol=RTOL, atol=ATOL, equal_nan=True)
    steps = {**dict.fromkeys(make_golden.SAMPLED, sampled),
             **dict.fromkeys(make_golden.EVERY_STEP, range(1, len(want) + 1))}.get(key)
    if steps is None:
        return f"{key!r} differs: got {got.tolist()}, golden {want.tolist()}"
    row = int(np.argmax(bad.reshape(len(want), -1).any(axis=1)))
    return (f"{key!r} first differs at control step {steps[row]} ({int(bad.sum())} entries "
            f"differ): got {got[row].tolist()}, golden {want[row].tolist()}")


@pytest.mark.parametrize("case", list(make_golden.CASES))
def test_replay_matches_the_golden(case, backend):
    meta, want = _load(case)
    assert meta == make_golden.meta(case), (
        "the case's settings changed since its golden was made (steps, sampling, seed): "
        "regenerate only for an intentional change")
    got = make_golden.rollout(case)
    assert sorted(got) == sorted(want)
    sampled = want["steps_sampled"].tolist()
    order = [k for k in make_golden.SAMPLED + make_golden.EVERY_STEP if k in want]
    for key in order + sorted(set(want) - set(order)):  # the state first
        g, w = got[key], want[key]
        assert g.shape == w.shape, f"{key!r}: shape {g.shape}, golden {w.shape}"
        same = (np.array_equal(g, w) if w.dtype.kind in "biu"
                else np.allclose(g, w, rtol=RTOL, atol=ATOL, equal_nan=True))
        if not same:
            pytest.fail(f"[{backend}] {case}: " + _first_mismatch(key, g, w, sampled))


@pytest.mark.parametrize("case", list(make_golden.CASES))
def test_goldens_include_avoidance(case):
    """Every golden reaches the shield (else it would not guard it), and is small."""
    meta, data = _load(case)
    assert data["shield_counts"].sum() > 0
    assert data["all_shield_active"].shape[0] == meta["steps"]
    assert np.isfinite(data["closest"]).all()
    assert make_golden.path(case).stat().st_size < 150_000
