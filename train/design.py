"""``unicycle design``: the avoidance design of Section 4.3 / Appendix C, with its certificate.

Either one design per shielding vehicle of a scenario (``--scenario NAME``, a paper scenario or
any registered one with ``--option KEY=VALUE``; a generator's identical vehicles share one
report) or one
design from raw physical parameters (``--m --l --rho --J --M --k --R --r-star`` and a sensing
model).
Without ``--theta``/``--eps`` the automatic design searches them. ``--control-dt`` (default
0.02 s, the envs' period; 0 for the paper's continuous time) adds the sampled-data conditions
(``hold_stability``, ``eq21_sampled``; see :mod:`unicycle_env.safety.design`).

Several neighbours (:mod:`unicycle_env.safety.neighbours`, Theorem M). Each report adds the
certificate that knows m: under ``--rule`` (default ``most_urgent``) the spacing D between
entities that keeps condition (S), how many fit within R at that spacing, and with
``--neighbours m`` whether m entities sensed at once are certified (else the change that would
certify them). With ``--scenario`` it also reports the scenario's densities over
``--draws`` draws: the closest obstacles, starts and goals against D, and the most entities
within R of a vehicle. ``--json`` prints ``{"vehicles": [{"name", "vehicle", "avoidance",
"certificate", "assumptions", "neighbours"}], "density": {...}}``.

Exit status: 0 with a report (certified or not; ``--require-certified`` makes an uncertified
design exit 1), 2 with a one-line reason for invalid or infeasible input.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from unicycle_env.params import VehicleParams
from unicycle_env.safety.avoidance import RULES
from unicycle_env.safety.design import (
    MODES,
    AvoidanceDesign,
    agent_designs,
    auto_design,
    design,
    scenario_designs,
)
from unicycle_env.safety.neighbours import (
    NeighbourCertificate,
    density_report,
    neighbour_certificate,
)
from unicycle_env.scenarios import Scenario, make_scenario, scenario_names
from unicycle_env.sensing import SensingModel

from ._args import (
    add_dataclass_options,
    check_minimums,
    make_parser,
    parse_assignments,
    parse_into,
    run_cli,
)
from .io import SCHEMA_VERSION

__all__ = ["DesignArgs", "designs_for", "report", "main"]


def _opt(help_text: str, **kw: Any) -> Any:
    return dataclasses.field(default=None, metadata={"help": help_text, **kw})


@dataclasses.dataclass
class DesignArgs:
    """Options of ``unicycle design`` (units in each help line)."""

    scenario: str | None = _opt("scenario: one design per shielding vehicle (a generator's "
                                "identical vehicles share one report)",
                                choices=list(scenario_names()))
    m: float | None = _opt("mass [kg]")
    l: float | None = _opt("distance between the wheels [m]")
    rho: float | None = _opt("wheel radius [m]")
    J: float | None = _opt("moment of inertia [kg m^2]")
    M: float | None = _opt("wheel torque bound [N m]")
    k: float | None = _opt("damping gain k [1/s], > sqrt(l M/(2 J rho))")
    d: float = dataclasses.field(default=0.33, metadata={"help": "body diameter [m]"})
    R: float | None = _opt("detection radius R [m]")
    r_star: float | None = _opt("antitarget radius r* [m] (default: d + L)")
    r: float | None = _opt("avoidance radius r [m] (default: r*)")
    delay: float = dataclasses.field(default=0.0, metadata={"help": "sensing delay [s]"})
    other_speed: float = dataclasses.field(
        default=0.0, metadata={"help": "bound on the other agent's centroid speed eta_j^c [m/s]"})
    noise: float = dataclasses.field(
        default=0.0, metadata={"help": "radius of uniform disc noise [m]"})
    quantization: float = dataclasses.field(
        default=0.0, metadata={"help": "grid step of the reported position [m]"})
    theta: float | None = _opt("design angle theta [rad] (default: automatic search)")
    eps: float | None = _opt("epsilon [m] (default: automatic search)")
    mode: str = dataclasses.field(default="noncooperative",
                                  metadata={"help": "which theorem: 4.1 or 4.2",
                                            "choices": list(MODES)})
    other_L: float | None = _opt("L_j of the other vehicle [m] for the cooperative sigma "
                                 "(default: this vehicle's L)")
    objective: str = dataclasses.field(
        default="min-conflict", metadata={"help": "automatic design: smallest h, or largest "
                                                  "(21) margin",
                                          "choices": ["min-conflict", "max-margin"]})
    control_dt: float = dataclasses.field(
        default=0.02, metadata={"help": "control period [s] the law runs at, as in the envs "
                                        "(0: the paper's continuous time); adds the "
                                        "sampled-data conditions of unicycle_env.safety.design"})
    rule: str = dataclasses.field(
        default="most_urgent", metadata={"help": "composition rule for several entities at once "
                                                 "(the neighbour certificate's reach)",
                                         "choices": list(RULES)})
    neighbours: int | None = _opt("number m of entities sensed at once to certify (default: "
                                  "report how many fit)", min=1)
    draws: int = dataclasses.field(default=20, metadata={
        "help": "with --scenario: draws of the scenario for its density report", "min": 1})
    json: bool = dataclasses.field(default=False, metadata={"help": "print JSON"})
    require_certified: bool = dataclasses.field(
        default=False, metadata={"help": "exit 1 when a design (or the neighbour certificate of "
                                          "--neighbours) is not certified"})
    scenario_options: dict = dataclasses.field(default_factory=dict, metadata={
        "cli": False, "help": "scenario options (--option KEY=VALUE)"})


_RAW = ("m", "l", "rho", "J", "M", "k", "R")


def _scenario(args: DesignArgs) -> Scenario:
    """The scenario of ``--scenario`` (a generator's first draw, ``default_rng(0)``)."""
    assert args.scenario is not None  # (called only with --scenario)
    family = make_scenario(args.scenario, **args.scenario_options)
    return family if isinstance(family, Scenario) else family.sample(np.random.default_rng(0))


def designs_for(args: DesignArgs) -> list[tuple[str, AvoidanceDesign]]:
    """The designs the options ask for; ``ValueError`` for invalid or missing options."""
    if args.scenario is not None:
        defaults = {f.name: f.default for f in dataclasses.fields(DesignArgs)}
        kept = ("scenario", "control_dt", "json", "require_certified", "rule", "neighbours",
                "draws", "scenario_options")
        given = [name for name, default in defaults.items()
                 if name not in kept and getattr(args, name) != default]
        if given:  # a paper scenario fixes the vehicle, sensing and design: nothing is ignored
            flags = ", --".join(n.replace("_", "-") for n in given)
            raise ValueError(f"--scenario cannot be combined with --{flags} (the scenario "
                             "fixes them; give raw parameters instead of --scenario)")
        if isinstance(make_scenario(args.scenario, **args.scenario_options), Scenario):
            return scenario_designs(_scenario(args), args.control_dt)  # one per vehicle
        designs = scenario_designs(_scenario(args), args.control_dt)
        seen: set[int] = set()  # a generator's identical vehicles share their design objects
        out = []
        for name, d in designs:
            if id(d) not in seen:
                seen.add(id(d))
                out.append((name, d))
        return out
    if args.scenario_options:
        raise ValueError("--option needs --scenario")
    missing = [name for name in _RAW if getattr(args, name) is None]
    if missing:
        raise ValueError("give --scenario NAME, or all of --m --l --rho --J --M --k --R "
                         f"(missing: --{', --'.join(missing)})")
    # (none of them None: checked just above)
    vehicle = VehicleParams(m=args.m, l=args.l, rho=args.rho, J=args.J, M=args.M, k=args.k,  # type: ignore[arg-type]
                            d=args.d)
    sensing = SensingModel(delay=args.delay, noise_radius=args.noise,
                           quantization=args.quantization)
    r_star = float(vehicle.r_star) if args.r_star is None else args.r_star
    other_L = float(vehicle.L) if args.other_L is None else args.other_L
    kwargs: dict[str, Any] = dict(R=args.R, r_star=r_star, sensing=sensing,
                                  other_speed=args.other_speed, other_L=other_L, r=args.r,
                                  mode=args.mode, control_dt=args.control_dt)
    if (args.theta is None) != (args.eps is None):
        raise ValueError("give both --theta and --eps, or neither (automatic design)")
    if args.theta is None:
        d = auto_design(vehicle, objective=args.objective, **kwargs)
    else:
        assert args.eps is not None  # (given with theta: checked just above)
        d = design(vehicle, theta=args.theta, eps=args.eps, **kwargs)
    return [("vehicle", d)]


def report(name: str, d: AvoidanceDesign) -> str:
    """A readable report of one design."""
    v, a, c = d.vehicle.derived(), d.avoidance_dict(), d.certificate
    lines = [name]
    lines.append(f"  vehicle     F = {v['F']:.4g} m/s^2   tau_max = {v['tau_max']:.4g} 1/s^2   "
                 f"L = {v['L']:.4g} m   mu_bar = {v['mu_bar']:.4g} m/s^2")
    lines.append(f"              eta = {v['eta']:.4g} m/s   v_max = {v['v_max']:.4g} m/s   "
                 f"omega_max = {v['omega_max']:.4g} rad/s")
    lines.append(f"  sensing     Delta = {a['Delta']:.4g} m   other speed eta_j^c = "
                 f"{d.other_speed:.4g} m/s   mode = {d.mode}")
    lines.append(f"  sampling    control_dt = {d.control_dt:.4g} s   Delta_hold = "
                 f"{d.Delta_hold:.4g} m" + ("   (continuous time)" if d.control_dt == 0 else ""))
    lines.append(f"  avoidance   r = {a['r']:.4g} m   r_eps = {a['r_eps']:.4g} m   r_bar = "
                 f"{a['r_bar']:.4g} m   h = {a['h']:.4g} m   R = {a['R']:.4g} m")
    lines.append(f"              theta = {a['theta']:.4g} rad   eps = {a['eps']:.4g} m   "
                 f"Gamma = {a['Gamma']:.4g}   c = {a['c']:.4g}   K_a = {a['K_a']:.4g}")
    verdict = "CERTIFIED" if c.certified else "NOT CERTIFIED"
    lines.append(f"  certificate {verdict} by {c.theorem}")
    return "\n".join(lines + _condition_lines(c.conditions, c.suggestions))


def _condition_lines(conditions: dict, suggestions: Sequence[str]) -> list[str]:
    """One line per checked condition (ok, FAIL, or "no" for a sufficient one), then the
    suggestions."""
    lines = []
    for cname, cond in conditions.items():
        mark = "ok  " if cond.holds else ("FAIL" if cond.required else "no  ")
        note = "" if cond.required else "  (sufficient only)"
        lines.append(f"    [{mark}] {cname:<15} margin {cond.margin:+.4g}   {cond.reference}{note}")
    return lines + [f"    suggestion: {s}" for s in suggestions]


def neighbours_report(c: NeighbourCertificate) -> str:
    """The neighbour certificate of one design, as report lines."""
    verdict = "CERTIFIED" if c.certified else "NOT CERTIFIED"
    asked = "any number that fits" if c.neighbours is None else f"m = {c.neighbours}"
    lines = [f"  neighbours  {verdict} by Theorem M (rule {c.rule}, {asked} sensed at once)"]
    for pair, D in c.separation.items():
        lines.append(f"              {pair}: spacing D = {D:.4g} m keeps (S); at most "
                     f"{c.most_sensed[pair]} fit within R at that spacing")
    return "\n".join(lines + _condition_lines(c.conditions, c.suggestions))


def density_lines(density: dict) -> str:
    """The scenario's density report (:func:`unicycle_env.safety.neighbours.density_report`)."""
    lines = [f"densities over the draws (rule {density['rule']}; inside: the share of draws "
             "whose closest pair is farther apart than D)"]
    for key in ("obstacles", "starts", "goals"):
        if key in density:
            c = density[key]
            closest = ("none within 2D" if c["min"] is None else f"{c['min']:.4g} m")
            lines.append(f"  {key:<10} closest {closest}   D = {c['D']:.4g} m   inside "
                         f"{100 * c['inside']:.0f} %")
    lines.append(f"  crowd      at most {density['crowd']['start']} entities within R of a "
                 f"vehicle at the start, {density['crowd']['goal']} at the goals")
    return "\n".join(lines)


def to_json(designs: list[tuple[str, AvoidanceDesign]],
            neighbours: dict[str, NeighbourCertificate] | None = None,
            density: dict | None = None) -> dict:
    """The ``--json`` document."""
    neighbours = neighbours or {}
    out: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "vehicles": [
        {"name": name, **d.to_dict(),
         **({"neighbours": neighbours[name].to_dict()} if name in neighbours else {})}
        for name, d in designs]}
    if density is not None:
        out["density"] = density
    return out


def _neighbour_certificates(args: DesignArgs, designs: list[tuple[str, AvoidanceDesign]],
                            ) -> dict[str, NeighbourCertificate]:
    """Each design's neighbour certificate, with the other kind's design of the same vehicle
    when the scenario has both (so that the spacing of mixed pairs is known)."""
    obstacles: list = []
    vehicles: list[dict[str, AvoidanceDesign]] = []
    if args.scenario is not None:
        sc = _scenario(args)
        obstacles = [o.center for o in sc.obstacles]
        vehicles = agent_designs(sc, args.control_dt)
    out = {}
    for name, d in designs:  # (a scenario's vehicle: its designs of both kinds, equal to d's)
        own = next((ds for ds in vehicles if any(x == d for x in ds.values())),
                   {"static" if d.other_speed == 0 else "moving": d})
        out[name] = neighbour_certificate(own, args.rule, args.neighbours, obstacles)
    return out


def build_parser(prog: str = "unicycle design") -> argparse.ArgumentParser:
    parser = make_parser(prog, __doc__)
    add_dataclass_options(parser, DesignArgs)
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="with --scenario: scenario option (TOML value), repeatable, e.g. "
                             "n_agents=128")
    return parser


def main(argv: Sequence[str] | None = None, prog: str = "unicycle design") -> int:
    """Entry point of ``unicycle design`` / ``python -m unicycle_env.train.design``."""
    parser = build_parser(prog)
    args = parse_into(DesignArgs, parser, argv)

    def run() -> int:
        check_minimums(args)
        args.scenario_options = parse_assignments(parser.parse_args(argv).option, "--option")
        designs = designs_for(args)
        nbrs = _neighbour_certificates(args, designs)
        density = None
        if args.scenario is not None:
            density = density_report(make_scenario(args.scenario, **args.scenario_options),
                                     args.rule, args.control_dt, draws=args.draws)
        if args.json:
            print(json.dumps(to_json(designs, nbrs, density), indent=2))
        else:
            print("\n\n".join(report(name, d) + "\n" + neighbours_report(nbrs[name])
                              for name, d in designs))
            if density is not None:
                print("\n" + density_lines(density))
        certified = all(d.certificate.certified for _, d in designs)
        if args.neighbours is not None:
            certified = certified and all(c.certified for c in nbrs.values())
        return 1 if args.require_certified and not certified else 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
