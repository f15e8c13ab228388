"""Helpers shared by the test modules (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

import numpy as np

from unicycle_env.train import cli


def run_unicycle(argv, capsys) -> tuple[int, str]:
    """``(exit status, stderr)`` of ``unicycle ARGV`` (argparse's exits caught)."""
    capsys.readouterr()
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    return code, capsys.readouterr().err.strip()


def push_beyond_lemma_2_1(env) -> float:
    """Put the ego of a reset ``Tracking-v0`` (possibly wrapped) beyond Lemma 2.1's speeds
    (1.9 × v_max and ω_max, which raw torques can reach), heading at Example 1's first
    obstacle, and sense it without error (the estimates set to the true centres: the push
    does not hang on one noise draw); returns its torque limit M [N m]."""
    w = env.unwrapped.world
    p = w.params
    w.state[0, 0] = [1.665 - 0.6 - float(p.L[0]), 0.0, 0.0, 1.9 * float(p.v_max[0]),
                     1.9 * float(p.omega_max[0])]
    w.sense(env.unwrapped.np_random)
    held = w.neighbours[0, 0] >= 0
    w.est[0, 0, held] = w.hist[0, w.ptr, w.neighbours[0, 0, held]]
    return float(p.M[0])


def compiled_qp_solve(u0, a, b, rho, mask=None):
    """The compiled stages' two-variable QP (``unicycle_env.world.kernels._qp_solve``, the
    function the CBF-QP's compiled filter stage calls per vehicle), called from Python on
    programs ``(..., 2)``, ``(..., K, 2)``, ``(..., K)`` like :func:`unicycle_env.safety.qp2.solve`
    (its checks included): ``(u, slack)``. numba compiles the function for this call."""
    from unicycle_env.safety.qp2 import _finite
    from unicycle_env.world import kernels

    u0, a, b, rho = _finite(u0, a, b, rho)
    lead, K = u0.shape[:-1], np.shape(b)[-1]
    mask = np.ones(np.shape(b), bool) if mask is None else np.asarray(mask, bool)
    M = int(np.prod(lead))
    rho = np.broadcast_to(np.asarray(rho, float), lead).reshape(M)
    u0 = np.asarray(u0, float).reshape(M, 2)
    a = np.asarray(a, float).reshape(M, K, 2)
    b = np.asarray(b, float).reshape(M, K)
    mask = mask.reshape(M, K)
    out, slack = np.empty((len(u0), 2)), np.empty(len(u0))
    for m in range(len(u0)):
        ax, ay, bb = a[m, :, 0].copy(), a[m, :, 1].copy(), b[m].copy()
        out[m, 0], out[m, 1], slack[m] = kernels._qp_solve(
            u0[m, 0], u0[m, 1], ax, ay, bb, np.ascontiguousarray(mask[m]), rho[m], K,
            np.empty(K))
    return out.reshape(lead + (2,)), slack.reshape(lead)
