"""Table 1 and Table 2 reproduced from the raw physical parameters; invalid input."""

import math

import numpy as np
import pytest

from unicycle_env.params import PRESETS, VehicleParams, preset

# (preset, F, tau_max, L, mu_bar, eta) as printed in the paper's tables, with their rounding.
TABLE = [
    ("paper-example1", 2.083, 16.93, 0.123, 1.56, 0.19),
    ("paper-example2", 1.25, 16.25, 0.077, 0.938, None),
    ("irobot-create", 2.083, 16.93, 0.123, 1.56, 0.19),
]


@pytest.mark.parametrize("name,F,T,L,mu,eta", TABLE)
def test_tables_reproduced(name, F, T, L, mu, eta):
    p = preset(name)
    assert p.F == pytest.approx(F, abs=5e-4)
    assert p.tau_max == pytest.approx(T, abs=5e-3)
    assert p.L == pytest.approx(L, abs=5e-4)
    assert p.mu_bar == pytest.approx(mu, abs=5e-3)
    if eta is not None:
        assert p.eta == pytest.approx(eta, abs=5e-3)


def test_example1_notes_values():
    # NOTES §3: mu_bar = 1.5627 and eta = 0.190 for Example 1.
    p = preset("paper-example1")
    assert p.mu_bar == pytest.approx(1.5627, abs=5e-5)
    assert p.eta == pytest.approx(0.190, abs=5e-4)
    # The paper prints r* = d + L = 0.443 m, but d + L = 0.33 + 0.123 = 0.453 m (an arithmetic
    # slip; Example 2's 0.407 = 0.33 + 0.077 is right). The scenarios use the printed 0.443.
    assert p.r_star == pytest.approx(0.453, abs=5e-4)


def test_example2_table_eta_is_centroid_bound():
    # Table 1 prints eta = 0.155 for Example 2: that is F/k (Lemma 2.1), not mu_bar/k (notes §3).
    p = preset("paper-example2")
    assert p.v_max == pytest.approx(0.155, abs=5e-4)
    assert p.eta == pytest.approx(0.116, abs=5e-4)
    assert p.centroid_speed_bound <= p.v_max
    assert p.r_star == pytest.approx(0.407, abs=5e-4)


def test_bounds_formulas_are_consistent():
    p = preset("paper-example1")
    assert p.v_max == pytest.approx(p.F / p.k)
    assert p.omega_max == pytest.approx(p.tau_max / p.k)
    # Remark 2.1 with L = F/T: both branches of the min equal F(1 - T/k^2).
    assert min(p.F - p.L * p.tau_max**2 / p.k**2, p.L * p.tau_max - p.tau_max * p.F / p.k**2) == \
        pytest.approx(p.mu_bar)


@pytest.mark.parametrize("field", ["m", "l", "rho", "J", "M", "k", "d"])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_invalid_values_name_the_parameter(field, bad):
    kwargs = PRESETS["paper-example1"].as_dict()
    kwargs[field] = bad
    with pytest.raises(ValueError, match=rf"VehicleParams\.{field}\b"):
        VehicleParams(**kwargs)


def test_k_below_sqrt_tau_max_is_rejected():
    kwargs = PRESETS["paper-example1"].as_dict()
    kwargs["k"] = 4.0  # sqrt(16.93) = 4.11
    with pytest.raises(ValueError, match="sqrt\\(tau_max\\)"):
        VehicleParams(**kwargs)


def test_unknown_preset():
    with pytest.raises(ValueError, match="allowed"):
        preset("nope")


def test_stack_matches_singles():
    a, b = PRESETS["paper-example1"], PRESETS["paper-example2"]
    s = VehicleParams.stack([a, b])
    assert s.batch_shape == (2,)
    np.testing.assert_allclose(s.mu_bar, [a.mu_bar, b.mu_bar])
    assert s[1].L == pytest.approx(b.L)
    with pytest.raises(ValueError):
        VehicleParams.stack([])
