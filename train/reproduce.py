"""``unicycle reproduce``: the paper's five scenarios with the analytic agent and the shield.

For every scenario (its whole duration, the scenario's own shielding vehicles) it writes
figures like the paper's — ``NAME_trajectories.png`` (Figures 3, 6, 11, 13, 15: four moments,
with the detection, conflict and avoidance circles), ``NAME_distances.png`` (Figures 4, 7, 12,
14, 16: ‖z_i − z_j^c‖ against time with r and R), ``NAME_tracking.png`` (tracking error and
heading), ``NAME_torques.png`` (Figures 5, 8: wheel torques against ±M) — plus
``summary.json`` (``{"schema_version", "command", "args", "scenarios": {NAME: {...}},
"sha256"}``: the options and a sha256 of the content) and ``report.md``, which sets each claim
of the paper beside the measured figure. All outputs are written atomically.

``--out`` is checked before any work: it must be, or be creatable as, a writable folder, and
must not hold another run's outputs (a ``summary.json`` of other options, or outputs that
record none) unless ``--overwrite``, which deletes them; the same options into the same folder
run again and replace the outputs. Errors are one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.safety.design import scenario_designs
from unicycle_env.scenarios import PAPER_SCENARIOS, make_scenario

from ._args import MAX_DURATION, make_parser, run_cli
from .evaluate import make_policy
from .figures import pyplot, save_png, trajectory_panels
from .io import atomic_write_json, atomic_write_text, claim_out, run_record
from .plugins import PLUGIN_HELP, SHIELD_HELP, canonical_plugins, load_plugins, parse_shields
from .progress import Counter, Progress
from .rollout import Recording, run_episodes

if TYPE_CHECKING:
    from unicycle_env.safety.base import ShieldSpec
    from unicycle_env.world import World

REPRODUCE_POLICIES = ("tracking", "tracking-resolve")
"""The nominal layers ``unicycle reproduce --policy`` runs (the paper's law (10), or with the
deadlock resolution of :mod:`unicycle_env.agents.resolve` above it)."""

__all__ = ["reproduce_scenario", "CLAIMS", "OUTPUTS", "build_parser", "prepare", "main"]

FIGURES = ("trajectories", "distances", "tracking", "torques")
OUTPUTS = ("summary.json", "report.md",
           *(f"{name}_{kind}.png" for name in PAPER_SCENARIOS for kind in FIGURES))
"""The files a reproduce run writes into its ``--out``."""

CLAIMS = {
    "paper-example1": "The vehicle avoids both obstacles every time (Fig. 4a) and returns to "
                      "its circle once the conflict is resolved (Fig. 4b); torques stay well "
                      "below M = 333.3 mN (Fig. 5).",
    "paper-example2": "The vehicles never enter each other's avoidance regions (Fig. 7a); "
                      "conflicts near t = 225 s and 450 s; tracking errors converge once apart "
                      "(Fig. 7b); no torque reaches M = 200 mN (Fig. 8).",
    "paper-experiment1": "Vehicle 2 never enters vehicle 1's avoidance region (Fig. 12a); "
                         "encounters near t = 35, 75, 115, 155 s.",
    "paper-experiment2": "The vehicles never enter the avoidance region (Fig. 14a); they stop, "
                         "bounce and pass (delay-induced bouncing).",
    "paper-experiment3": "The vehicles never enter the avoidance region (Fig. 16a), converge "
                         "to their set-points and their headings settle (Theorem 3.2).",
}
"""The paper's claim for each scenario (Sections 6 and 7)."""


def reproduce_scenario(name: str, *, shield: ShieldSpec = True, seed: int = 0,
                       duration: float | None = None, quiet: bool = True,
                       policy: str = "tracking", progress: Progress | None = None,
                       ) -> tuple[dict, Recording, World]:
    """Run one paper scenario with law (10) and return ``(summary, recording, world)``.

    ``progress``: a :class:`~unicycle_env.train.progress.Progress` whose steps the run advances
    (``unicycle reproduce``'s line over its scenarios; the caller counts the scenario done);
    without it the run has a line of its own unless ``quiet``.

    ``shield`` is the safety filter of the scenario's shielding vehicles (a spec of
    :func:`unicycle_env.safety.base.make_filter`: ``True``/``"avoidance"``, the paper's law;
    ``"none"``; any registered name or an instance).

    ``tracking_claim_holds`` is judged over the whole horizon: for trajectories every free
    stretch of >= 20 s ends below 1 cm *and* the run ends with nothing sensed and every error
    below 1 cm (the paper's claim is convergence once apart, so a run cut inside a conflict or
    stalled at the horizon fails); for set-points the final errors are below 5 cm and the
    headings settled (Theorem 3.2). ``converged_at`` [s] is the first recorded time from which
    every error stays below that tolerance (``convergence_tolerance`` [m]) to the end, or None;
    ``ends_in_conflict``: something is sensed at the last step."""
    from unicycle_env.safety.base import is_no_filter, make_filter

    chosen = make_filter(shield)
    scenario = make_scenario(name)
    template = scenario.sample(np.random.default_rng(0))
    dt = 0.02
    T = template.duration if duration is None else duration
    steps = int(round(T / dt))
    snaps = [T * f for f in (0.25, 0.5, 0.75, 1.0)]
    prog: Progress | Counter
    if progress is None:
        prog = Progress(f"reproduce {name}", 1, enabled=not quiet)
    else:
        progress.set_note(name)
        prog = Counter(progress, episodes=False)
    agent = TrackingAgent() if policy == "tracking" else make_policy(policy, scenario)
    rows, rec = run_episodes(scenario, agent, shield=chosen, episodes=1, seed=seed,
                             batch=1, max_steps=steps, record=True, snapshot_times=snaps,
                             progress=prog)
    assert rec is not None  # (record=True)
    arr = rec.arrays()
    designs = scenario_designs(template)
    shielding = [] if is_no_filter(chosen) else template.shielding
    n = len(template.agents)
    # Distances of the ordered pairs whose first vehicle shields (all vehicles if none does).
    firsts = shielding or list(range(n))
    dist = arr["distance"]  # (T, N, E)
    pair_min = float(np.min(dist[:, firsts, :]))
    from unicycle_env.world import World

    world = World(scenario, 1)
    r_pairs = world.pair_table(world.gain_r)  # (N, E)
    r = float(np.min(r_pairs[firsts]))
    entered = bool(np.any(dist[:, firsts, :] < r_pairs[firsts][None]))
    peak = float(np.max(np.abs(arr["torques"]) / np.asarray(world.params.M)[None, :, None]))
    set_point = all(not np.any(a.reference.lissajous()["amp"])  # type: ignore[attr-defined]
                    for a in template.agents)  # (the paper's references are Lissajous forms)
    heading = None
    if set_point:
        k5 = min(int(round(5.0 / dt)), len(arr["phi"]))  # the last 5 s (or the whole run)
        heading = bool(np.max(np.abs(arr["phi"][-1] - arr["phi"][-k5])) < 1e-3)
    # Return to the reference after each conflict: every stretch of at least 20 s with nothing
    # sensed ends with a tracking error below 1 cm (trajectories); set-points must be reached.
    free = ~arr["sensed"].any(axis=1)
    returns, start = [], None
    for k, f in enumerate(np.append(free, False)):
        if f and start is None:
            start = k
        elif not f and start is not None:
            if (k - start) * dt >= 20.0:
                returns.append(float(arr["error"][k - 1].max()))
            start = None
    final = [float(e) for e in arr["error"][-1]]
    # The claim is judged at the horizon too, never vacuously: a trajectory run must end with
    # nothing sensed and every error below 1 cm (a run cut inside a conflict, or stalled,
    # fails); a set-point run within 5 cm with the heading settled.
    tol = 0.05 if set_point else 0.01
    ends_in_conflict = bool(not free[-1])  # type: ignore[index]  # (numpy types any(axis) loosely)
    if set_point:
        tracking_ok = max(final) < tol and bool(heading)
    else:
        tracking_ok = (all(e < tol for e in returns) and not ends_in_conflict
                       and max(final) < tol)
    # Convergence: the first recorded time from which every error stays below tol to the end.
    below = arr["error"].max(axis=1) < tol
    late = np.flatnonzero(~below)
    converged_at = (None if not below[-1] else
                    float(arr["t"][late[-1] + 1] if late.size else arr["t"][0]))
    stalled = arr["error"].max(axis=1) > 0.3
    summary = {
        "min_distance": pair_min, "r": r, "entered_avoidance_region": entered,
        "peak_torque_ratio": peak,
        "final_tracking_error": final,
        "heading_settled": heading,
        "error_after_free_stretches": returns,
        "ends_in_conflict": ends_in_conflict,
        "convergence_tolerance": tol,
        "converged_at": converged_at,
        "time_far_from_reference": float(stalled.sum() * dt),
        "safety_claim_holds": bool(not entered and peak <= 1.0),
        "tracking_claim_holds": bool(tracking_ok),
        "collision": bool(rows[0]["collision"] or any(r_["collision"] for r_ in rows)),
        "duration": float(arr["t"][-1]),
        "certificate": {label: d.certificate.certified for label, d in designs},
        "certificate_failed": {label: d.certificate.failed for label, d in designs},
        "shield": chosen.name,
    }
    return summary, rec, world


def _figures(name: str, rec: Recording, world: World, out: Path, shield: str = "avoidance",
             policy: str = "tracking") -> list[Path]:
    plt = pyplot()
    paths = []
    arr = rec.arrays()
    t = arr["t"]
    extra = [x for x, default in ((shield, "avoidance"), (policy, "tracking")) if x != default]
    title = f"{name} ({', '.join(extra)})" if extra else name  # names another filter or policy
    p = out / f"{name}_trajectories.png"
    trajectory_panels(rec, p, title if extra else None)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(9, 4))
    firsts = [i for i in range(world.N) if world.shielded[i]] or list(range(world.N))
    for i in firsts:
        for e in range(world.E):
            if e == i:
                continue
            label = (f"$z_{i + 1}$ to vehicle {e + 1}" if e < world.N else
                     f"$z_{i + 1}$ to obstacle {e - world.N + 1}" if e < world.N + world.M else
                     f"$z_{i + 1}$ to mover {e - world.N - world.M + 1}")
            ax.plot(t, arr["distance"][:, i, e], lw=1, label=label)
    i0 = firsts[0]
    # the radii in greys and black, never a curve's colour: the curves use the colour cycle
    ax.axhline(world.pair_table(world.gain_r)[i0].max(), color="black", lw=1.6,
               label="r (avoidance)")
    ax.axhline(world.R[i0], color="dimgray", lw=1, ls="--", label="R (detection)")
    d0 = world.designs[i0].get("moving") or world.designs[i0].get("static")
    assert d0 is not None  # (every vehicle has a moving or a static design)
    ax.axhline(d0.r_bar, color="gray", lw=1, ls=":", label=r"$\bar{r}$ (conflict)")
    ax.set_ylim(0, max(2.0 * world.R.max(), 1.0))
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$\|z_i - z_j^c\|$ [m]")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{title}: distances (Figures 4a, 7a, 12a, 14a, 16a)")
    p = out / f"{name}_distances.png"
    save_png(fig, p)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(9, 4))
    ax2 = ax.twinx()
    for i in range(world.N):
        ax.plot(t, arr["error"][:, i], lw=1, label=f"‖z̃_{i + 1}‖")
        ax2.plot(t, arr["phi"][:, i], ls="--", color="darkred", lw=0.8, alpha=0.7 + 0.3 * (i == 0),
                 label=f"φ_{i + 1}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tracking error [m]")
    ax2.set_ylabel("heading φ [rad]")
    ax.legend(loc="upper left", fontsize=7)
    ax2.legend(loc="upper right", fontsize=7)
    ax.set_title(f"{title}: tracking error and heading (Figures 4b, 7b, 12b, 14b, 16b)")
    p = out / f"{name}_tracking.png"
    save_png(fig, p)
    paths.append(p)

    fig, axes = plt.subplots(world.N, 1, figsize=(9, 3 * world.N), squeeze=False)
    M = np.asarray(world.params.M)
    for i in range(world.N):
        ax = axes[i, 0]
        ax.plot(t, 1e3 * arr["torques"][:, i, 1], lw=0.8, label=f"τ_R{i + 1}")
        ax.plot(t, 1e3 * arr["torques"][:, i, 0], lw=0.8, label=f"τ_L{i + 1}")
        for sgn in (1, -1):
            ax.axhline(sgn * 1e3 * M[i], color="k", lw=1, ls=":")
        ax.set_ylabel("torque [mN m]")
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(f"{title}: wheel torques against ±M (Figures 5, 8)")
    p = out / f"{name}_torques.png"
    save_png(fig, p)
    paths.append(p)
    return paths


def report(results: dict, shield: str = "avoidance", policy: str = "tracking") -> str:
    """``report.md``: each claim of the paper beside the measured figure."""
    law = ("the avoidance law (16)-(18) with the true gradient of (17)" if shield == "avoidance"
           else f"the safety filter {shield!r}")
    nominal = ("Analytic tracking law (10) with g = (23)" if policy == "tracking" else
               "Analytic tracking law (10) with g = (23) and the deadlock resolution of "
               "unicycle_env.agents.resolve above it")
    lines = ["# Reproduction of the paper's examples and experiments", "",
             f"{nominal}, {law} as the shield of each scenario's "
             "avoiding vehicles, 50 Hz control, RK4 with 4 substeps, torques held between "
             "control instants.", "",
             "Safety: no distance below r and |τ| <= M. Tracking (trajectories): after every "
             "stretch of at least 20 s with nothing sensed the error is below 1 cm, and the run "
             "ends with nothing sensed and every error below 1 cm (a run cut inside a conflict "
             "fails); (set-points) the set-point is reached within 5 cm with the heading "
             "settled. Converged: the time from which every error stays below that tolerance "
             "to the end.", "",
             "| scenario | the paper's claim | measured | safety holds | tracking holds |",
             "|---|---|---|---|---|"]
    for name, s in results.items():
        measured = (f"min ‖z_i − z_j^c‖ = {s['min_distance']:.3f} m vs r = {s['r']:.3f} m; "
                    f"peak torque {100 * s['peak_torque_ratio']:.0f} % of M; final tracking "
                    f"error {', '.join(f'{e:.3g}' for e in s['final_tracking_error'])} m; "
                    f"{s['time_far_from_reference']:.0f} s with an error above 0.3 m")
        if s["heading_settled"] is not None:
            measured += f"; heading settled: {'yes' if s['heading_settled'] else 'no'}"
        tol = f"{100 * s['convergence_tolerance']:.0f} cm"
        measured += (f"; below {tol} from t = {s['converged_at']:.1f} s on"
                     if s["converged_at"] is not None else f"; not below {tol} at the end")
        if s["ends_in_conflict"]:
            measured += "; ends inside a conflict"
        yes = {True: "yes", False: "no"}
        lines.append(f"| {name} | {CLAIMS[name]} | {measured} | {yes[s['safety_claim_holds']]} "
                     f"| {yes[s['tracking_claim_holds']]} |")
    lines += ["", "## Certificates of the paper's designs", "",
              "| design | certified | failed conditions |", "|---|---|---|"]
    for s in results.values():
        for label, ok in s["certificate"].items():
            failed = ", ".join(s["certificate_failed"][label]) or "-"
            lines.append(f"| {label} | {'yes' if ok else 'no'} | {failed} |")
    lines += ["", "Simulations stay out of the avoidance region whether or not the theorems "
              "certify the design (notes §4): a certificate is sufficient, not necessary.", ""]
    return "\n".join(lines)


def build_parser(prog: str = "unicycle reproduce") -> argparse.ArgumentParser:
    """The argument parser of ``unicycle reproduce`` (its module docstring as the help)."""
    parser = make_parser(prog, __doc__)
    parser.add_argument("--out", default="results/reproduce", help="output folder")
    parser.add_argument("--scenarios", default=",".join(PAPER_SCENARIOS),
                        help="comma-separated paper scenarios (default: all five)")
    parser.add_argument("--duration", type=float, default=None,
                        help="simulated time per scenario [s] (default: the paper's)")
    parser.add_argument("--shield", default="avoidance",
                        help="the safety filter of each scenario's avoiding vehicles: "
                             + SHIELD_HELP + " (one; default: avoidance, the paper's law)")
    parser.add_argument("--policy", default="tracking", choices=REPRODUCE_POLICIES,
                        help="the vehicles' nominal layer: tracking (law (10), the paper's) or "
                             "tracking-resolve (with the deadlock resolution of "
                             "unicycle_env.agents.resolve)")
    parser.add_argument("--plugin", default="", metavar="FILE_OR_MODULE",
                        help=PLUGIN_HELP)
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the outputs of an earlier run in --out first (without "
                             "it --out must hold none, or those of the same options)")
    return parser


def prepare(args: argparse.Namespace) -> tuple[Path, list[str]]:
    """``(out, scenario names)``: the options and ``--out`` checked before any work."""
    load_plugins([p for p in args.plugin.split(",") if p.strip()])
    args.shield = parse_shields(args.shield, single=True)[0]
    names = [s for s in args.scenarios.split(",") if s.strip()]
    names = [s.strip() for s in names]
    if not names:
        raise ValueError("--scenarios must list at least one paper scenario; allowed: "
                         f"{', '.join(PAPER_SCENARIOS)}")
    unknown = [s for s in names if s not in PAPER_SCENARIOS]
    if unknown:
        raise ValueError(f"unknown paper scenario(s) {unknown}; allowed: "
                         f"{', '.join(PAPER_SCENARIOS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"--scenarios lists a scenario twice: {args.scenarios!r}")
    if args.duration is not None and not (math.isfinite(args.duration)
                                          and 0 < args.duration <= MAX_DURATION):
        raise ValueError(f"--duration must be a number in (0, {MAX_DURATION:g}] [s], got "
                         f"{args.duration}")
    out = claim_out(args.out, command="reproduce", args=_run_args(args, names), files=OUTPUTS,
                    overwrite=args.overwrite)
    return out, names


def _run_args(args: argparse.Namespace, names: list[str]) -> dict:
    return {"policy": args.policy, "scenarios": names, "duration": args.duration,
            "shield": args.shield, "plugin": canonical_plugins(args.plugin)}


def _steps(name: str, duration: float | None) -> int:
    """Control periods of one scenario's run [-] (its duration, or ``duration``, at 50 Hz)."""
    T = make_scenario(name).sample(np.random.default_rng(0)).duration if duration is None \
        else duration
    return int(round(T / 0.02))


def main(argv: Sequence[str] | None = None, prog: str = "unicycle reproduce") -> int:
    """Entry point of ``unicycle reproduce`` / ``python -m unicycle_env.train.reproduce``."""
    args = build_parser(prog).parse_args(argv)

    def run() -> int:
        out, names = prepare(args)
        record = run_record("reproduce", _run_args(args, names))
        results = {}
        bar = Progress("reproduce", len(names), unit="scenarios", enabled=not args.quiet,
                       steps_total=sum(_steps(name, args.duration) for name in names))
        with bar:
            for name in names:
                summary, rec, world = reproduce_scenario(
                    name, shield=args.shield, policy=args.policy, duration=args.duration,
                    progress=bar)
                summary["figures"] = [p.name for p in _figures(name, rec, world, out,
                                                               args.shield, args.policy)]
                results[name] = summary
                atomic_write_json(out / "summary.json", {**record, "scenarios": results})
                bar.advance(1)
        text = report(results, args.shield, args.policy)
        atomic_write_text(out / "report.md", text)
        print(text)
        print(f"results: {out / 'report.md'}, {out / 'summary.json'}, {out}/*.png")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
