"""Outputs worth looking at (issue 27, point 6): progress that counts the work asked for (never
beyond 100 %, no negative ETA, periodic lines without a terminal, steps on Ray), bench's line
per item, and readable figures with legends."""

from __future__ import annotations

import io
import re
from types import SimpleNamespace

import numpy as np
import pytest

from tests.helpers import run_unicycle
from unicycle_env.train import progress as P
from unicycle_env.world import kernels as _accel

pytestmark = pytest.mark.e2e  # whole commands, their progress and figures


class Clock:
    """A fake ``progress._now``: time moves only when told."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Tty(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(P, "_now", c)
    monkeypatch.setattr(_accel, "COMPILE_HOOKS", [])  # the lines counted, whatever the cache
    return c


class _Dispatcher:
    """A stand-in for numba's dispatcher that has compiled nothing in this process."""

    signatures: list = []
    overloads: dict = {}
    _cache = SimpleNamespace(_cache_file=object())  # numba has a cache folder

    def __call__(self, *args):
        return 0, 0, 0


def test_a_progress_says_when_a_step_kernel_is_compiled_and_only_then(monkeypatch):
    """The first call of a stages kernel that numba's cache lacks is said under the progress
    shown (naming the kernel, how to compile ahead; another line without a cache); a cached
    kernel, a second call or a quiet progress say nothing."""
    monkeypatch.setattr(_accel, "COMPILE_HOOKS", [])
    lacking = {"run"}
    monkeypatch.setattr(_accel, "cached", lambda name: name not in lacking)
    s = io.StringIO()
    with P.Progress("eval", 3, stream=s):
        runner = _accel.Runner(_Dispatcher())
        runner()
        lacking.clear()
        _accel.Runner(_Dispatcher())()  # cached now: nothing
    noted = [x for x in _lines(s.getvalue()) if "compiling" in x]
    assert len(noted) == 1, s.getvalue()
    assert noted[0].startswith("eval: compiling the step kernel run,")
    assert "python -m unicycle_env.world.warm" in noted[0]
    hook, = _accel.COMPILE_HOOKS
    hook("run_parallel", False)  # no writable cache folder
    assert "every process compiles it (set NUMBA_CACHE_DIR)" in s.getvalue()
    q = io.StringIO()
    P.Progress("eval", 3, stream=q, enabled=False)
    lacking.add("run")
    _accel.Runner(_Dispatcher())()
    assert q.getvalue() == "" and s.getvalue().count("compiling") == 2


def _lines(text: str) -> list[str]:
    return [x for x in re.split(r"[\r\n]", text) if x.strip()]


def _check_shares(lines: list[str]) -> None:
    """Every line: count <= total, share <= 100 %, no negative ETA."""
    for line in lines:
        m = re.search(r"(\d+)/(\d+) \w+ \((\d+) %\)", line)
        assert m, line
        assert int(m.group(1)) <= int(m.group(2)) and int(m.group(3)) <= 100, line
        assert "ETA -" not in line and not re.search(r"-\d+ s\b", line), line


def test_without_a_terminal_a_line_every_interval_and_at_the_end(clock):
    out = io.StringIO()  # not a terminal (a log, CI)
    bar = P.Progress("eval", 20, stream=out, interval=10.0, steps_total=20 * 100)
    for _ in range(20):  # 20 batches of 100 steps, one step a second
        for _ in range(100):
            clock.t += 0.01
            bar.advance_steps(1)
        bar.advance_episodes(1)
    lines = _lines(out.getvalue())
    # the start, one line per 10 s of the 20 s, the end: not one line per batch (20) or step
    assert 3 <= len(lines) <= 4, lines
    assert lines[0].startswith("eval: 0/20 episodes (0 %)") and "ETA ?" in lines[0]
    assert lines[-1].startswith("eval: 20/20 episodes (100 %), 2000 steps"), lines[-1]
    assert "ETA" not in lines[-1]  # done: no estimate left
    _check_shares(lines)
    mid = [x for x in lines[1:-1]]
    assert all("ETA 0:" in x for x in mid), mid  # the estimate: seconds, never negative


def test_progress_never_exceeds_100_percent_nor_gives_a_negative_eta(clock):
    out = io.StringIO()
    bar = P.Progress("train", 256, stream=out, unit="timesteps", interval=0.0,
                     auto_close=False)
    for n in (0, 128, 256, 384, 512):  # a run that plays beyond its total (whole rollouts)
        clock.t += 1.0
        bar.update_to(n)
        assert bar.n <= 256 and 0.0 <= bar.fraction() <= 1.0
        assert bar.eta() is None or bar.eta() >= 0.0
    bar.close()
    lines = _lines(out.getvalue())
    _check_shares(lines)
    assert lines[-1].startswith("train: 256/256 timesteps (100 %)"), lines[-1]
    # steps beyond an estimate: the share stays below 100 % until the work is done
    bar = P.Progress("x", 2, stream=io.StringIO(), steps_total=10, interval=0.0)
    bar.advance_steps(50)
    assert bar.fraction() < 1.0 and "(99 %)" in bar.text()
    assert P.duration(-5) == "0:00" and P.duration(None) == "?" and P.duration(3725) == "1:02:05"


def test_in_a_terminal_one_live_line(clock):
    out = Tty()
    with P.Progress("certify", 3, stream=out) as bar:
        for k in range(3):
            clock.t += 1.0
            bar.advance(1, steps=500)
            if k == 0:
                P.write("certify: a message", out)  # goes around the bar, on a line of its own
    text = out.getvalue()
    assert "\r" in text and text.endswith("\n") and text.count("\n") == 2  # one line, redrawn
    assert "\rcertify: a message\n" in text
    assert "3/3 episodes (100 %), 1500 steps" in _lines(text)[-1]
    _check_shares([x for x in _lines(text) if x.startswith("certify: |")])


def test_nothing_with_quiet_and_one_line_when_nothing_is_left(clock):
    out = io.StringIO()
    with P.Progress("eval", 5, stream=out, enabled=False) as bar:
        bar.advance(5, steps=10)
    assert out.getvalue() == ""
    P.Progress("eval", 4, 4, stream=out)  # a finished run started again
    assert _lines(out.getvalue()) == ["eval: 4/4 episodes (100 %), 0:00 elapsed"]


def test_the_train_line_stops_at_the_requested_timesteps(clock):
    """``unicycle train --timesteps 256 --n-envs 2`` printed ``512/256 steps (200 %) ... ETA
    -1 s``: PPO finishes its rollout. The count now stops at 256 and the last line says 512
    were played."""
    from unicycle_env.train.sb3 import ProgressCallback

    out = io.StringIO()
    cb = ProgressCallback(256, venv=None, label="train ppo", stream=out)
    cb.model = SimpleNamespace(num_timesteps=0, ep_info_buffer=[{"r": -3.0}])
    cb._on_training_start()
    for n in range(2, 513, 2):
        cb.model.num_timesteps = n
        clock.t += 0.5
        cb._on_step()
    cb._on_training_end()
    lines = _lines(out.getvalue())
    _check_shares(lines)
    assert lines[-1].startswith("train ppo: 256/256 timesteps (100 %)"), lines[-1]
    assert "512 played" in lines[-1] and "mean return -3" in lines[-1]
    assert len(lines) <= 2 + 256 * 0.5 / P.LOG_INTERVAL + 1  # periodic, not per step


def test_eval_prints_periodic_lines_not_one_per_batch(tmp_path, capsys):
    code, err = run_unicycle(["eval", "--episodes", "12", "--batch", "1", "--max-steps", "3",
                              "--shield", "both", "--out", tmp_path], capsys)
    assert code == 0, err
    lines = [x for x in err.splitlines() if x.startswith("eval")]
    assert 2 <= len(lines) <= 4, lines  # 24 batches, a line at the start and at the end
    assert lines[-1].startswith("eval: 24/24 episodes (100 %), 72 steps"), lines[-1]
    _check_shares(lines)


def _fake_ray(units, fn, on_done, *, ray=None, workers=None, plugin=""):
    """``run_units`` as on Ray: the units without this process's progress, results returned."""
    assert ray == "local"
    for key, args in units:
        on_done(key, fn(*args))


def test_eval_on_ray_counts_the_steps_units_return(tmp_path, capsys, monkeypatch):
    """On Ray the line read ``0 steps``: now each returned unit brings its steps."""
    from unicycle_env.train import evaluate

    monkeypatch.setattr(evaluate, "run_units", _fake_ray)
    code, err = run_unicycle(["eval", "--episodes", "4", "--batch", "2", "--max-steps", "5",
                              "--shield", "on", "--ray", "local", "--out", tmp_path], capsys)
    assert code == 0, err
    last = [x for x in err.splitlines() if x.startswith("eval on Ray")][-1]
    assert last.startswith("eval on Ray: 4/4 episodes (100 %), 20 steps"), last


def test_certify_on_ray_counts_the_steps_units_return(tmp_path, capsys, monkeypatch):
    from unicycle_env.train import certify

    monkeypatch.setattr(certify, "run_units", _fake_ray)
    code, err = run_unicycle(["certify", "--episodes", "4", "--vehicles", "2",
                              "--outside-episodes", "0",
                              "--neighbour-episodes", "0", "--duration", "0.2", "--ray", "local",
                              "--out", tmp_path], capsys)
    assert code == 0, err
    last = [x for x in err.splitlines() if x.startswith("certify")][-1]
    m = re.match(r"certify avoidance on Ray: 4/4 episodes \(100 %\), (\d+) steps", last)
    assert m and int(m.group(1)) > 0, last
    import json

    units = json.loads((tmp_path / "checkpoint.json").read_text())["units"]
    assert units and not any("steps" in u for u in units.values())  # a count, not a result


@pytest.mark.ray
def test_eval_on_a_real_ray_instance_counts_steps(tmp_path, capsys):
    ray = pytest.importorskip("ray")
    try:
        code, err = run_unicycle(["eval", "--episodes", "2", "--batch", "1", "--max-steps",
                                  "4", "--shield", "off", "--ray", "local", "--workers", "1",
                                  "--out", tmp_path], capsys)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert code == 0, err
    last = [x for x in err.splitlines() if x.startswith("eval on Ray")][-1]
    assert last.startswith("eval on Ray: 2/2 episodes (100 %), 8 steps"), last


def test_bench_says_each_item_as_it_starts_and_its_result(tmp_path, capsys, monkeypatch):
    """``unicycle bench --quick`` was silent for minutes: a line per item when it starts and
    its result when done (the measurements themselves replaced by stand-ins here)."""
    from unicycle_env.train import bench

    def stand_in(result: dict, text: str):
        def measure(*args):
            args[-1](text)
            return result
        return measure

    monkeypatch.setattr(bench, "_load_warning", lambda: "")
    monkeypatch.setattr(bench, "_single", stand_in({"ratio": 1.0}, "1. single step: ours"))
    monkeypatch.setattr(bench, "_multi", stand_in({}, "2. multi N=3: ours"))
    monkeypatch.setattr(bench, "_batched", stand_in({}, "3. batched B=1: ours"))
    monkeypatch.setattr(bench, "_overheads", stand_in(
        {"shield_overhead": 1.0, "delay_overhead": 1.0, "cbf_vs_avoidance_step": 1.0},
        "4. overheads"))
    monkeypatch.setattr(bench, "_scaling", stand_in({"4": {"per_agent_step": 1.0}},
                                                    "5. scaling"))
    monkeypatch.setattr(bench, "_swarm", stand_in(
        {f"{k}_{N}": {"per_agent_step": 1.0, "agent_steps_per_s": 1.0} for k in ("random", "goals")
         for N in (64, 1024)}, "5b. swarms"))
    monkeypatch.setattr(bench, "_user_filter", stand_in(
        {f"{k}_vs_builtin_{w}": 1.0 for k in ("subclass", "python") for w in ("single", "1024")},
        "5c. a user's filter"))
    monkeypatch.setattr(bench, "_memory", stand_in({}, "memory: B=8192"))
    monkeypatch.setattr(bench, "_cold_start", stand_in({}, "cold start: a fresh process"))
    code, err = run_unicycle(["bench", "--quick", "--skip-ppo", "--out", tmp_path], capsys)
    assert code == 0, err
    lines = err.splitlines()
    for k in range(1, 10):
        started = [i for i, x in enumerate(lines) if x.startswith(f"bench [{k}/10]")
                   and ": started" in x]
        results = [i for i, x in enumerate(lines) if x.startswith(f"bench [{k}/10]")
                   and ": started" not in x]
        assert len(started) == 1 and results and results[0] > started[0], (k, lines)
    assert any(x.startswith("bench [10/10]") and "skipped (--skip-ppo)" in x for x in lines)


# --- figures -----------------------------------------------------------------------------------
def _capture(monkeypatch, modules) -> list:
    """Record every figure the modules save (as laid out for saving), then save it."""
    from unicycle_env.train import figures

    seen = []
    real = figures.save_png

    def save(fig, path, *args, **kwargs):
        figures.readable(fig)
        seen.append((path.name, fig, _facts(fig)))
        real(fig, path, *args, **kwargs)

    for module in modules:
        monkeypatch.setattr(module, "save_png", save)
    return seen


def _facts(fig) -> dict:
    from matplotlib.text import Text

    texts = [t for t in fig.findobj(Text) if t.get_text() and t.get_visible()]
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    return {"legend": [t.get_text() for lg in legends for t in lg.get_texts()],
            "width": fig.get_size_inches()[0],
            "smallest": min(t.get_fontsize() for t in texts)}


def test_compare_figures_have_legends_and_readable_text(tmp_path, capsys, monkeypatch):
    from unicycle_env.train import compare, evaluate, figures

    seen = _capture(monkeypatch, [compare, evaluate, figures])
    code, err = run_unicycle(["compare", "--policies", "tracking,zero", "--scenarios",
                              "paper-example1", "--conditions", "exact,as-designed",
                              "--shield", "both", "--episodes", "1", "--max-steps", "5",
                              "--quiet", "--out", tmp_path], capsys)
    assert code == 0, err
    names = {name for name, _, _ in seen}
    assert {"safety_vs_tracking.png", "intervention.png", "conditions.png", "arrivals.png",
            "summary.png"} <= names, names
    for name, _, facts in seen:
        assert facts["legend"], name
        assert facts["width"] <= figures.MAX_WIDTH + 1e-9, (name, facts)
        assert facts["smallest"] >= figures.MIN_FONT, (name, facts)
    safety = next(f for n, _, f in seen if n == "safety_vs_tracking.png")
    # each run named once in the legend, no labels written on the points
    assert any("tracking / paper-example1 / exact / filter avoidance" in " ".join(t.split())
               for t in safety["legend"]), safety["legend"]
    fig = next(fig for n, fig, _ in seen if n == "safety_vs_tracking.png")
    assert not fig.axes[0].texts


def test_the_conditions_figure_stays_narrow_with_many_scenarios(tmp_path, monkeypatch):
    """The README's conditions figure was 2816 x 704 px (25.6 in wide): one column per
    scenario. Scenarios are rows now; the figure stays within MAX_WIDTH."""
    from unicycle_env.train import compare, figures

    seen = _capture(monkeypatch, [compare])
    metric = {"value": 0.1, "ci95": [0.05, 0.2], "n": 4}
    runs = [{"policy": "tracking", "scenario": sc, "condition": c, "shield": sh,
             "unsafe": metric, "tracking_rmse": metric}
            for sc in ("paper-example1", "clutter", "crossing", "intruder")
            for c in ("exact", "as-designed", "delta-2x", "delay+0.5")
            for sh in ("none", "avoidance", "cbf-qp", "cbf-qp-robust")]
    compare._plot_conditions(runs, tmp_path / "conditions.png")
    (_, fig, facts), = seen
    assert facts["width"] <= figures.MAX_WIDTH and facts["smallest"] >= figures.MIN_FONT
    assert {"none", "avoidance", "cbf-qp", "cbf-qp-robust"} <= set(facts["legend"])
    from PIL import Image

    with Image.open(tmp_path / "conditions.png") as im:
        w, h = im.size
    assert w <= figures.MAX_WIDTH * figures.DPI and h > w / 2, (w, h)  # not a 4:1 strip


def test_trajectory_panels_have_a_legend_of_vehicles_obstacles_and_references():
    from unicycle_env.scenarios import make_scenario
    from unicycle_env.train import figures
    from unicycle_env.train.evaluate import make_policy
    from unicycle_env.train.rollout import run_episodes

    scenario = make_scenario("paper-example1")
    _, rec = run_episodes(scenario, make_policy("tracking", scenario), shield="avoidance",
                          episodes=1, seed=0, batch=1, max_steps=10, record=True,
                          snapshot_times=(0.04, 0.1, 0.2))
    fig = figures.trajectory_figure(rec, "example")
    labels = [t.get_text() for lg in fig.legends for t in lg.get_texts()]
    for needed in ("vehicle 1 and its trail", "reference", "obstacle", "detection radius R",
                   "conflict radius r̄", "avoidance radius r"):
        assert needed in labels, labels
    assert "mover (non-cooperative)" not in labels  # only what the world has
    figures.pyplot().close(fig)


def test_a_swarm_is_drawn_to_scale_with_who_has_arrived():
    """Above SWARM_VIEW vehicles the snapshot is the swarm view: one collection of bodies
    coloured by arrival (the title counts them), the obstacles to scale, no per-vehicle
    circles; its legend says what the colours mean."""
    from matplotlib.collections import EllipseCollection, LineCollection

    from unicycle_env.render import SWARM_VIEW
    from unicycle_env.scenarios import make_scenario
    from unicycle_env.train import figures
    from unicycle_env.train.evaluate import make_policy
    from unicycle_env.train.rollout import run_episodes

    scenario = make_scenario("goals", n_agents=SWARM_VIEW + 1)
    _, rec = run_episodes(scenario, make_policy("tracking", scenario), shield="avoidance",
                          episodes=1, seed=0, batch=1, max_steps=20, record=True,
                          snapshot_times=(0.2,))
    world, _ = rec.snapshots[0]
    done = figures.at_set_point(world)
    assert done.shape == (SWARM_VIEW + 1,) and not done.any()  # 0.2 s in: none arrived
    world.ref["center"][0, :3] = world.front_points()[0, :3]  # three at their set-points
    assert figures.at_set_point(world).sum() == 3
    fig = figures.trajectory_figure(rec, "swarm")
    ax = fig.axes[0]
    discs = [c for c in ax.collections if isinstance(c, EllipseCollection)]
    assert len(discs) == 2 and any(isinstance(c, LineCollection) for c in ax.collections)
    assert not ax.patches  # no per-vehicle circles
    assert ax.get_title().endswith(f"3 of {SWARM_VIEW + 1} at their set-points")
    labels = [t.get_text() for lg in fig.legends for t in lg.get_texts()]
    assert "vehicle on its way, and its trail" in labels and "obstacle" in labels
    assert "detection radius R" not in labels
    figures.pyplot().close(fig)


def test_overlapping_tick_labels_are_turned_and_small_text_grows():
    from unicycle_env.train import figures

    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.bar(np.arange(20), np.ones(20))
    ax.set_xticks(np.arange(20))
    ax.set_xticklabels([f"a long label {k}" for k in range(20)], fontsize=6)
    ax.legend(["bars"], fontsize=5)
    figures.readable(fig)
    assert ax.get_xticklabels()[0].get_rotation() in (30, 45, 90)
    assert min(t.get_fontsize() for t in ax.get_xticklabels()) >= figures.MIN_FONT
    assert ax.get_legend().get_texts()[0].get_fontsize() >= figures.MIN_FONT
    fig2, ax2 = plt.subplots(figsize=(6, 3))
    ax2.bar([0, 1, 2], [1, 2, 3])
    ax2.set_xticks([0, 1, 2])
    ax2.set_xticklabels(["a", "b", "c"])
    figures.readable(fig2)
    assert ax2.get_xticklabels()[0].get_rotation() == 0  # room enough: left as they are
    plt.close(fig)
    plt.close(fig2)
