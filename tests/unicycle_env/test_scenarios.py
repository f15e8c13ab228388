"""The scenario registry: options from Python, user scenarios in every entry point, bounds that
contain every sample, the ``unicycle scenarios`` listing and the renamed ``circle`` option."""

import dataclasses
import json
import subprocess
import sys
import typing
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401 - registers unicycle_env/Tracking-v0
from unicycle_env import multi_v0, scenarios
from unicycle_env.params import PRESETS
from unicycle_env.scenarios import (
    GENERATORS,
    PAPER_SCENARIOS,
    AgentSpec,
    Scenario,
    ScenarioOption,
    describe,
    make_scenario,
    options,
    register_fixed,
    register_scenario,
    scenario_names,
    scenario_option,
    unregister_scenario,
)
from unicycle_env.scenarios.base import reference_bounds
from unicycle_env.scenarios.generators import feasible_omega
from unicycle_env.trajectories import Circle
from unicycle_env.world import World

UNITS = {"-", "m", "rad", "s", "m/s", "m/s^2", "1/s^2", "rad/s"}
BUILT_IN = tuple(PAPER_SCENARIOS) + ("circle", "crossing", "clutter", "intruder", "swap",
                                     "goals")
USER = "test-ring"
IROBOT = PRESETS["irobot-create"]


@dataclasses.dataclass(frozen=True)
class Ring:
    """A test scenario: one vehicle on a circle of random phase."""

    radius: float = scenario_option(1.0, "m", "reference circle radius")
    fraction: float = scenario_option(0.5, "-", "share of Theorem 3.1's budget")
    duration: float = scenario_option(20.0, "s", "episode length")

    def _omega(self) -> float:
        return feasible_omega(self.radius, IROBOT, 0.7, self.fraction)

    def sample(self, rng):
        phase = float(rng.uniform(-np.pi, np.pi))
        start = self.radius * np.array([np.cos(phase), np.sin(phase)])
        agent = AgentSpec(params=IROBOT, reference=Circle(self.radius, self._omega(), phase=phase),
                          initial_state=(start[0], start[1], phase + np.pi / 2, 0.0, 0.0),
                          G=0.7)
        return Scenario(USER, (agent,), duration=self.duration, arena=self.radius + 1.0)

    def bounds(self):
        w = self._omega()
        return {"arena": self.radius + 1.0, "ref_velocity": self.radius * w,
                "ref_acceleration": self.radius * w**2}


@pytest.fixture
def user_scenario():
    """``Ring`` registered as ``test-ring`` for one test, unregistered afterwards."""
    register_scenario(USER)(Ring)
    try:
        yield USER
    finally:
        unregister_scenario(USER)
    assert USER not in scenario_names()


# --- options from Python -----------------------------------------------------------------------

def test_built_ins_are_registered_in_order():
    assert scenario_names()[:len(BUILT_IN)] == BUILT_IN
    assert scenarios.SCENARIOS[:len(BUILT_IN)] == BUILT_IN
    assert list(GENERATORS) == ["circle", "crossing", "clutter", "intruder", "swap", "goals"]
    assert {describe(n).kind for n in PAPER_SCENARIOS} == {"fixed"}
    assert all(describe(n).description for n in BUILT_IN)


@pytest.mark.parametrize("name", BUILT_IN)
def test_options_match_the_dataclass_fields(name):
    opts = options(name)
    if name in PAPER_SCENARIOS:
        assert opts == [] and isinstance(make_scenario(name), Scenario)
        return
    cls = GENERATORS[name]
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.name != "name"]
    assert [o.name for o in opts] == [f.name for f in fields]
    for o, f in zip(opts, fields, strict=True):
        assert isinstance(o, ScenarioOption)
        assert (o.type, o.default, o.unit, o.help) == (hints[f.name], f.default,
                                                       f.metadata["unit"], f.metadata["help"])
        assert o.unit in UNITS and o.help
        assert getattr(cls(), f.name) == o.default  # the default the generator really uses
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts[0].default = 1.0
    # every option is accepted by make_scenario, by name
    assert make_scenario(name, **{o.name: o.default for o in opts}) == cls()


def test_options_of_an_unknown_name():
    with pytest.raises(ValueError, match="unknown scenario 'nowhere'; allowed: paper-example1"):
        options("nowhere")
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("nowhere")


# --- a user's scenario -------------------------------------------------------------------------

def test_a_user_scenario_is_usable_everywhere(user_scenario):
    from unicycle_env.scenarios import SCENARIOS  # read now: includes the user's

    assert user_scenario in SCENARIOS and user_scenario in scenarios.SCENARIOS
    assert GENERATORS[user_scenario] is Ring
    assert [o.name for o in options(user_scenario)] == ["radius", "fraction", "duration"]

    world = World(user_scenario, 2)
    assert world.B == 2 and world.N == 1 and world.template.name == USER

    env = gym.make("unicycle_env/Tracking-v0", scenario=user_scenario, radius=1.3)
    assert env.unwrapped.scenario == Ring(radius=1.3)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step(np.zeros(2, np.float32))
    assert env.observation_space.contains(obs)
    env.close()

    par = multi_v0.parallel_env(scenario=user_scenario, duration=5.0)
    obs, _ = par.reset(seed=0)
    assert list(obs) == ["robot_0"]
    par.close()

    with pytest.raises(ValueError, match=r"unknown option\(s\) \['radiu'\] for scenario "
                                         r"'test-ring'; allowed: radius, fraction, duration"):
        make_scenario(user_scenario, radiu=1.0)


def test_registering_a_name_twice_needs_replace(user_scenario):
    with pytest.raises(ValueError, match="'test-ring' is already registered .*replace=True"):
        register_scenario(user_scenario)(Ring)
    with pytest.raises(ValueError, match="'circle' is already registered"):
        register_fixed("circle", make_scenario("paper-example1"))
    assert GENERATORS["circle"] is scenarios.CircleTracking

    @dataclasses.dataclass(frozen=True)
    class Wider(Ring):
        """A wider ring."""

        radius: float = scenario_option(2.0, "m", "reference circle radius")

    register_scenario(user_scenario, replace=True)(Wider)
    assert make_scenario(user_scenario) == Wider() and describe(user_scenario).description == \
        "A wider ring."
    assert scenario_names().count(user_scenario) == 1


def test_a_fixed_user_scenario_takes_no_options():
    fixed = make_scenario("paper-example1")
    register_fixed("test-fixed", fixed, description="example 1 again")
    try:
        assert make_scenario("test-fixed") is fixed and options("test-fixed") == []
        assert describe("test-fixed").kind == "fixed" and "test-fixed" not in GENERATORS
        with pytest.raises(ValueError, match="'test-fixed' takes no options"):
            make_scenario("test-fixed", radius=1.0)
        assert World("test-fixed", 1).N == 1
    finally:
        unregister_scenario("test-fixed")
    with pytest.raises(ValueError, match="unknown scenario 'test-fixed'"):
        unregister_scenario("test-fixed")


def _dc(**fields):
    ns = {"__annotations__": {k: float for k in fields}, **fields,
          "sample": Ring.sample, "bounds": Ring.bounds}
    return dataclasses.dataclass(frozen=True)(type("Bad", (), ns))


@pytest.mark.parametrize(("target", "match"), [
    (_dc(radius=dataclasses.field(default=1.0)), "'radius' needs metadata 'unit' and 'help'"),
    (_dc(radius=dataclasses.field(default=1.0, metadata={"unit": "m"})), "needs metadata"),
    (_dc(radius=dataclasses.field(metadata={"unit": "m", "help": "x"})), "needs a default"),
    (_dc(name=dataclasses.field(default="other")), "'name' defaults to 'other'"),
    (Ring(), "decorates a dataclass"),
    (type("NoSample", (), {}), "decorates a dataclass"),
    (dataclasses.dataclass(type("NoBounds", (), {"sample": Ring.sample})), "needs bounds()"),
])
def test_bad_generators_are_refused(target, match):
    with pytest.raises(ValueError, match=match):
        register_scenario("test-bad")(target)
    assert "test-bad" not in scenario_names()


@pytest.mark.parametrize("name", ["", "two words", "-dash", "a,b", "k=v", 3])
def test_bad_names_are_refused(name):
    with pytest.raises(ValueError, match="a scenario name must be"):
        register_scenario(name)
    with pytest.raises(ValueError, match="a scenario name must be"):
        register_fixed(name, make_scenario("paper-example1"))


def test_generators_is_a_read_only_view():
    with pytest.raises(TypeError):
        GENERATORS["mine"] = Ring


# --- bounds contain every sample --------------------------------------------------------------

CASES = [(name, {}) for name in ("circle", "crossing", "clutter", "intruder", "swap")] + [
    ("circle", dict(min_radius=0.3, max_radius=3.0, speed_fraction=0.95, G=0.2)),
    ("circle", dict(min_radius=1.1, max_radius=1.1)),
    ("crossing", dict(n_agents=8, radius=3.0, jitter=0.0)),
    ("clutter", dict(n_obstacles=6, radius=2.5, obstacle_diameter=0.2)),
    ("intruder", dict(radius=0.8, intruder_speed=0.5)),
    ("swap", dict(n_agents=16, jitter=0.1)),
    ("swap", dict(n_agents=3, radius=4.0, jitter=0.3)),
]


def _violations(generator, seeds=range(50)) -> list[str]:
    """Where a sample leaves ``generator.bounds()``: its per-axis reference velocity [m/s] and
    acceleration [m/s^2] (analytic and from a dense evaluation of the reference), its arena,
    and every start, reference, obstacle and mover path inside ``[-arena, arena]^2``."""
    b = generator.bounds()
    out = []
    tol = 1e-9
    for seed in seeds:
        s = generator.sample(np.random.default_rng(seed))
        t = np.linspace(0.0, s.duration, 4001)
        if s.arena > b["arena"] + tol:
            out.append(f"seed {seed}: arena {s.arena} > {b['arena']}")
        for i, a in enumerate(s.agents):
            _, vel, acc = reference_bounds(a.reference)
            z, zd, zdd = a.reference(t)
            vel, acc = max(vel, np.abs(zd).max()), max(acc, np.abs(zdd).max())
            if vel > b["ref_velocity"] * (1 + tol) + tol:
                out.append(f"seed {seed} vehicle {i}: ref velocity {vel} > {b['ref_velocity']}")
            if acc > b["ref_acceleration"] * (1 + tol) + tol:
                out.append(f"seed {seed} vehicle {i}: ref acceleration {acc} > "
                           f"{b['ref_acceleration']}")
            for what, p in (("reference", z), ("start", np.asarray(a.initial_state[:2]))):
                if np.abs(p).max() > b["arena"]:
                    out.append(f"seed {seed} vehicle {i}: {what} leaves the arena")
        for j, o in enumerate(s.obstacles):
            if np.abs(o.center).max() > b["arena"]:
                out.append(f"seed {seed}: obstacle {j} outside the arena")
        for j, m in enumerate(s.movers):
            if np.abs(m.path(t)[0]).max() > b["arena"]:
                out.append(f"seed {seed}: mover {j} leaves the arena")
    return out


@pytest.mark.parametrize(("name", "opts"), CASES, ids=[f"{n}-{o}" for n, o in CASES])
def test_bounds_contain_every_sample(name, opts):
    assert _violations(make_scenario(name, **opts)) == []


@dataclasses.dataclass(frozen=True)
class _Shrunk:
    """A generator whose bounds are 10 % too small (the check must catch it)."""

    inner: object

    def sample(self, rng):
        return self.inner.sample(rng)

    def bounds(self):
        return {k: 0.9 * v for k, v in self.inner.bounds().items()}


@pytest.mark.parametrize("name", ["circle", "crossing", "clutter", "intruder", "swap"])
def test_the_bounds_check_catches_bounds_too_small(name):
    assert _violations(_Shrunk(make_scenario(name)), seeds=range(5))


def test_the_intruder_never_starts_on_the_vehicle():
    gen = make_scenario("intruder")
    for seed in range(200):  # about one draw in ten used to overlap (a ValueError)
        s = gen.sample(np.random.default_rng(seed))
        gap = np.linalg.norm(s.movers[0].path(0.0)[0] - np.asarray(s.agents[0].initial_state[:2]))
        assert gap >= 0.5 * (float(IROBOT.d) + s.movers[0].diameter)


# --- the renamed circle option -----------------------------------------------------------------

def test_the_old_circle_option_names_the_new_ones():
    with pytest.raises(ValueError, match=r"option 'radius_range' of scenario 'circle' was "
                                         r"renamed: use min_radius and max_radius"):
        make_scenario("circle", radius_range=(0.8, 1.5))
    with pytest.raises(ValueError, match="renamed: use min_radius and max_radius"):
        gym.make("unicycle_env/Tracking-v0", scenario="circle", radius_range=(0.8, 1.5))
    assert describe("circle").renamed == {"radius_range": "min_radius and max_radius [m]"}
    c = make_scenario("circle", min_radius=1.0, max_radius=1.2)
    radii = {s.agents[0].reference.radius for s in map(c.sample, map(np.random.default_rng,
                                                                         range(20)))}
    assert min(radii) >= 1.0 and max(radii) <= 1.2 and len(radii) == 20
    with pytest.raises(ValueError, match="max_radius must be >= min_radius"):
        make_scenario("circle", min_radius=1.5, max_radius=1.0)


# --- unicycle scenarios ------------------------------------------------------------------------

def test_the_cli_lists_every_scenario_and_option(user_scenario, capsys):
    from unicycle_env.train import scenarios as cli

    assert cli.main([]) == 0
    blocks = capsys.readouterr().out.split("\n\n")
    assert len(blocks) == len(scenario_names())
    for name, block in zip(scenario_names(), blocks, strict=True):
        head, *rows = block.splitlines()
        assert head == f"{name} ({describe(name).kind}): {describe(name).description}"
        if not options(name):
            assert rows == ["    no options"]
        for o in options(name):
            row = next(line for line in rows if line.split()[:1] == [o.name])
            assert row.split()[1:4] == [cli.type_name(o.type), repr(o.default), o.unit]
            assert row.endswith("  " + o.help)
    out = "\n\n".join(blocks)
    assert "radius_range: renamed, use min_radius and max_radius" in out

    assert cli.main(["--json", "circle", user_scenario]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [s["name"] for s in doc["scenarios"]] == ["circle", user_scenario]
    assert doc["scenarios"][1]["options"][0] == {"name": "radius", "type": "float",
                                                 "default": 1.0, "unit": "m",
                                                 "help": "reference circle radius"}

    assert cli.main(["nowhere"]) == 2
    assert "error: unknown scenario 'nowhere'; allowed:" in capsys.readouterr().err


def test_the_cli_is_a_unicycle_command_without_torch():
    from unicycle_env.train.cli import COMMANDS

    assert COMMANDS["scenarios"][0] == "unicycle_env.train.scenarios"
    code = ("import sys\n"
            "for m in ('torch', 'stable_baselines3'):\n"
            "    sys.modules[m] = None\n"
            "from unicycle_env.train.cli import main\n"
            "sys.exit(main(['scenarios', 'clutter']))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2], check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "obstacle_diameter  float  0.33     m" in res.stdout


def test_clutter_refuses_at_construction_the_counts_its_placement_jams_on():
    """A count of discs is placed at every reset or refused when the scenario is made, at
    once: 5 discs (a jammed placement not started over fails 7 of 200 resets) place
    at every one of 200 seeds; 6 and 7 (accepted and failing at resets, 7 of 0.26 m in 4 of 40)
    are refused; the band's capacity refuses 256, and 256 tiny discs on a wide circle (a
    minute of trial placements) are refused at once."""
    import time

    sc = make_scenario("clutter", n_obstacles=5)
    for seed in range(200):
        assert len(sc.sample(np.random.default_rng(seed)).obstacles) == 5
    assert make_scenario("clutter").sample(np.random.default_rng(6)).obstacles  # default: 4
    for given in ({"n_obstacles": 6}, {"n_obstacles": 7}, {"n_obstacles": 256},
                    {"n_obstacles": 7, "obstacle_diameter": 0.26},
                    {"n_obstacles": 256, "radius": 22.0, "obstacle_diameter": 0.01}):
        start = time.perf_counter()
        with pytest.raises(ValueError, match=r"n_obstacles = \d+ discs .* do not fit"):
            make_scenario("clutter", **given)
        assert time.perf_counter() - start < 5.0, given  # (a guard: ~0.05 s measured)
    with pytest.raises(ValueError, match="cannot start an episode: .* overlapping obstacle"):
        make_scenario("clutter", n_obstacles=1, obstacle_diameter=5.0)  # over the start
