"""``unicycle demo`` (``make demo``): the main job on the embedded paper scenarios.

1. ``DIR/design``: the avoidance design and certificate of every shielding vehicle of the five
   paper scenarios, the Theorem 3.1 feasibility of every reference (``designs.md``/``.json``),
   the law's authority ``‖∇V‖/mu_bar`` against distance (``designs.png``) and a frame after
   10 s of each scenario (``frames/NAME.png``).
2. ``DIR/reproduce``: ``unicycle reproduce`` — the five scenarios in full with the analytic
   agent and the shield: figures like the paper's, ``summary.json`` and ``report.md``.
3. ``DIR/eval``: a short ``unicycle eval --shield both`` of the analytic agent on the
   ``clutter`` generator (16 random episodes of 60 s).
4. ``DIR/certify``: a small ``unicycle certify`` (400 episodes inside the assumptions over 8
   random certified vehicles, 60 per m = 2, 3, 4 with several entities at once, 40 per case
   outside them).

Every output folder is checked before any work, as each command checks its ``--out``: a
writable folder (or one that can be created) holding no other run's outputs; ``--overwrite``
deletes earlier outputs there first. Errors are one line on stderr with exit status 2.
"""

from __future__ import annotations

import io
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from unicycle_env.safety.avoidance import avoidance_gradient
from unicycle_env.safety.design import AvoidanceDesign, scenario_designs
from unicycle_env.scenarios import PAPER_SCENARIOS, paper_scenario
from unicycle_env.trajectories import feasibility

from ._args import make_parser, parse_into, run_cli
from .design import report
from .figures import legend_below, pyplot, save_png
from .io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    claim_out,
    run_record,
    validate_out,
)
from .progress import duration, write

__all__ = ["DESIGN_OUTPUTS", "main"]

DESIGN_OUTPUTS = ("designs.md", "designs.json", "designs.png",
                  *(f"frames/{name}.png" for name in PAPER_SCENARIOS))
"""The files of ``DIR/design``."""

EVAL_ARGV = ["--policy", "tracking", "--scenario", "clutter", "--shield", "both",
             "--episodes", "16", "--max-steps", "3000", "--seed", "0"]
CONTROL_DT = 0.02
"""The envs' control period [s]: the designs are certified as they run (sampled data)."""
CERTIFY_ARGV = ["--episodes", "400", "--vehicles", "8", "--outside-episodes", "40",
                "--neighbour-episodes", "60"]


def _claim_all(root: Path, overwrite: bool, designs_only: bool) -> Path:
    """Check every output folder of the demo before any work; returns ``DIR/design``."""
    validate_out(root)
    out = claim_out(root / "design", command="demo", args={}, files=DESIGN_OUTPUTS,
                    overwrite=overwrite)
    if designs_only:
        return out
    from . import certify, evaluate, reproduce

    ow = ["--overwrite"] if overwrite else []
    reproduce.prepare(reproduce.build_parser().parse_args(
        ["--out", str(root / "reproduce"), *ow]))
    evaluate.prepare(parse_into(evaluate.EvalArgs, evaluate.build_parser(),
                                [*EVAL_ARGV, "--out", str(root / "eval"), *ow]))
    certify.claim(parse_into(certify.CertifyArgs, certify.build_parser(),
                             [*CERTIFY_ARGV, "--out", str(root / "certify"), *ow]))
    return out


def _figure(rows: list[tuple[str, AvoidanceDesign]], path: Path) -> None:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for label, d in rows:
        s = np.linspace(1e-3, d.R * 1.1, 800)
        z = np.stack([s, np.zeros_like(s)], axis=-1)
        g = avoidance_gradient(z, d.r, d.R, d.h, d.mu_bar, d.K_a)
        (line,) = ax.plot(s, np.linalg.norm(g, axis=-1) / d.mu_bar, label=label)
        ax.axvline(d.r, color=line.get_color(), lw=0.6, ls=":")
    ax.set_xlabel("estimated distance ‖z_i − ẑ_j‖ [m]")
    ax.set_ylabel("avoidance authority ‖∇V‖ / μ̄  [-]")
    ax.set_title("Avoidance law (16)-(18) of each paper design (dotted: r)")
    ax.grid(alpha=0.3)
    legend_below(fig, ax, ncol=2, title="design")
    save_png(fig, path)


def _frame(name: str, path: Path, seconds: float = 10.0) -> None:
    from unicycle_env import multi_v0
    from unicycle_env.scenarios import make_scenario

    scenario = make_scenario(name)
    shield = {f"robot_{i}" for i in scenario.shielding}  # type: ignore[attr-defined]  # (fixed)
    par = multi_v0.parallel_env(scenario=name, shield="avoidance", shielded_agents=shield,
                                render_mode="rgb_array")
    par.reset(seed=0)
    w = par.unwrapped.world
    par.render()
    for _ in range(int(round(seconds / w.dt))):
        a = w.tracking_actions()[0]
        par.step({agent: a[i] for i, agent in enumerate(par.agents)})
    frame = par.render()
    assert frame is not None  # (render_mode="rgb_array")
    import matplotlib.image

    buf = io.BytesIO()
    matplotlib.image.imsave(buf, frame, format="png")
    atomic_write_bytes(path, buf.getvalue())
    par.close()


def main(argv: Sequence[str] | None = None, prog: str = "unicycle demo") -> int:
    """Entry point of ``unicycle demo`` / ``python -m unicycle_env.train.demo``."""
    parser = make_parser(prog, __doc__)
    parser.add_argument("--out", default="results/demo",
                        help="output folder (default: %(default)s)")
    parser.add_argument("--designs-only", action="store_true",
                        help="only the design reports and frames (seconds, not minutes)")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the outputs of an earlier demo in --out first")
    args = parser.parse_args(argv)

    def run() -> int:
        root = Path(args.out)
        out = _claim_all(root, args.overwrite, args.designs_only)
        began, stages = time.perf_counter(), 1 if args.designs_only else 4

        def stage(k: int, what: str) -> None:
            write(f"demo [{k}/{stages}] {what} ({duration(time.perf_counter() - began)} "
                  "elapsed)")

        stage(1, f"designs, certificates and frames of the paper scenarios: {out}")
        rows, table, feas = [], [], []
        for name in PAPER_SCENARIOS:
            scenario = paper_scenario(name)
            for i, a in enumerate(scenario.agents):
                f = feasibility(a.reference, float(a.params.k), float(a.params.mu_bar), a.G)
                feas.append({"scenario": name, "vehicle": i + 1, "feasible": f.feasible,
                             "worst_value": f.worst_value, "worst_time": f.worst_time,
                             "limit": f.limit})
            for label, d in scenario_designs(scenario, CONTROL_DT):  # as the envs run it
                rows.append((label, d))
                print(report(label, d), end="\n\n")
                table.append({"name": label, **d.to_dict()})
        md = [f"| design | Δ [m] | r [m] | r̄ [m] | h [m] | R [m] | K_a | (21) margin | "
              f"sampled (21) at {CONTROL_DT:g} s | certified |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for label, d in rows:
            c = d.certificate
            md.append(f"| {label} | {d.Delta:.3f} | {d.r:.3f} | {d.r_bar:.3f} | {d.h:.3f} | "
                      f"{d.R:.3f} | {d.K_a:.3f} | {c.conditions['eq21'].margin:+.3f} | "
                      f"{c.conditions['eq21_sampled'].margin:+.3f} | "
                      f"{'yes' if c.certified else 'no: ' + ', '.join(c.failed)} |")
        md += ["", "| scenario | vehicle | max ‖z̈d + k żd‖ [m/s²] | μ̄ − G [m/s²] | "
               "Theorem 3.1 feasible |", "|---|---|---|---|---|"]
        for fe in feas:
            md.append(f"| {fe['scenario']} | {fe['vehicle']} | {fe['worst_value']:.4f} | "
                      f"{fe['limit']:.4f} | {'yes' if fe['feasible'] else 'no'} |")
        atomic_write_text(out / "designs.md", "\n".join(md) + "\n")
        atomic_write_json(out / "designs.json", {**run_record("demo", {}), "designs": table,
                                                 "feasibility": feas})
        _figure(rows, out / "designs.png")
        for name in PAPER_SCENARIOS:
            _frame(name, out / "frames" / f"{name}.png")
        print("\n".join(md))
        if args.designs_only:
            print(f"\nresults: {out}")
            return 0
        from . import evaluate, reproduce

        ow = ["--overwrite"] if args.overwrite else []
        stage(2, f"unicycle reproduce: the five paper scenarios in full: {root / 'reproduce'}")
        code = reproduce.main(["--out", str(root / "reproduce"), *ow])
        if code:
            return code
        stage(3, f"unicycle eval: 16 clutter episodes, shield on and off: {root / 'eval'}")
        code = evaluate.main([*EVAL_ARGV, "--out", str(root / "eval"), *ow])
        if code:
            return code
        from . import certify

        stage(4, "unicycle certify: 400 episodes inside the assumptions, 60 per m with several "
                 f"entities at once, 40 per case outside: {root / 'certify'}")
        code = certify.main([*CERTIFY_ARGV, "--out", str(root / "certify"), *ow])
        if code:
            return code
        write(f"demo: done in {duration(time.perf_counter() - began)}")
        print(f"\nresults:\n  designs and frames: {out}\n  reproduction: "
              f"{root / 'reproduce' / 'report.md'} (figures beside it)\n  evaluation: "
              f"{root / 'eval' / 'summary.md'}\n  certification (small; `unicycle certify` "
              f"for the full 10,000 episodes): {root / 'certify' / 'certify.md'}")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
