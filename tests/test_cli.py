"""The `mpnc` command line, in-process (shares the cached hover plant with other tests)."""
import argparse
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hoisting import USERS_OWN, env_without_hoisting

from mpnc_jax import cli, xla_cpu


class WorkStarted(Exception):
    pass


@pytest.fixture
def no_work(monkeypatch):
    """Any JAX set-up (the first expensive step of every command) fails the test."""
    def boom(*a, **k):
        raise WorkStarted("expensive work started before the argument error")
    monkeypatch.setattr(cli, "setup_jax", boom)


def test_trim_json_has_the_documented_keys(capsys):
    assert cli.main(["trim", "--json", "--no-cache"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for k in ("controls_deg", "theta_deg", "phi_deg", "lambda0", "power_hp"):
        assert k in rep
    assert set(rep["controls_deg"]) >= {"theta0", "theta1c", "theta1s", "thetaT"}
    # hover trim inside the paper's limits and the H-60 attitude band
    assert all(abs(v) < 20 for k, v in rep["controls_deg"].items() if k != "thetaT")
    assert 3 < rep["theta_deg"] < 6 and -4 < rep["phi_deg"] < -1


def test_fly_sdre_writes_result_trajectory_and_plots(tmp_path, capsys):
    from mpnc_jax import compile as mcompile
    from mpnc_jax import flight

    def whole_flight_programs():
        return sum(1 for k in list(mcompile._AOT_CACHE) if k[0] == id(flight.fly_scan_jit))

    out = tmp_path / "run"
    before = whole_flight_programs()
    # in-process: no persistent cache (it would stay configured for the rest of the test process;
    # the cache itself is tested in a CLI subprocess below)
    assert cli.main(["fly", "--controller", "sdre", "--out", str(out), "--no-cache"]) == 0
    cap = capsys.readouterr()
    assert "sdre" in cap.out and "cost" in cap.out
    # status lines say what the set-up is doing (the hover trim may already be cached in this
    # test process, so its lines are not required here)
    for phrase in ("compilation cache: off", "designing the LQ gain", "compiling",
                   "sdre: compiling its flight programs meanwhile, on placeholder values"):
        assert phrase in cap.err, phrase
    # compiled ahead on the placeholder scenario and flown on the real one: one program, not two
    cli._last_ahead.join(60)
    assert cli._last_ahead.flight == "sdre" and cli._last_ahead.error is None
    assert whole_flight_programs() == before + 1
    res = json.loads((out / "result.json").read_text())
    for k in ("system", "controller", "speed", "cost", "crashed", "crash_time_s", "rms_position_error",
              "max_position_error", "position_units", "control_effort", "wall_seconds"):
        assert k in res, k
    assert res["controller"] == "sdre" and res["speed"] == 20.0 and res["system"] == "helicopter"
    assert json.loads((out / "result_sdre.json").read_text()) == res
    traj = np.load(out / "trajectory_sdre.npz")
    assert traj["s"].shape[1] == 26 and traj["u"].shape[1] == 4
    # the cost in the JSON is the sum of the per-sample costs saved in the trajectory
    assert res["cost"] == pytest.approx(float(traj["cost"].sum()), rel=1e-12)
    for png in ("path3d_sdre.png", "controls_sdre.png"):
        assert (out / png).stat().st_size > 10_000
    phases = json.loads((out / "timings.json").read_text())["phases"]
    assert [p["t_s"] for p in phases] == sorted(p["t_s"] for p in phases)


def test_a_cli_process_writes_and_reuses_the_persistent_cache(tmp_path):
    # a fresh process (JAX fixes its cache at the first compile, so not in-process)
    cache = tmp_path / "cache"
    cmd = [sys.executable, "-m", "mpnc_jax.cli", "trim", "--json", "--cache-dir", str(cache)]   # flag beats env
    # without the session's hoisting flag (conftest), which the CLI sets for its own process
    # where the jaxlib needs it (and says so)
    env = env_without_hoisting()
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert first.returncode == 0, first.stderr[-2000:]
    assert f"compilation cache: {cache}" in first.stderr
    needs = xla_cpu._jaxlib_version() < xla_cpu._HOISTS_BY_DEFAULT and not USERS_OWN   # user's own: left
    assert ("XLA:CPU: small loops compiled whole" in first.stderr) == needs, first.stderr[-2000:]
    entries = set(os.listdir(cache / "jax"))
    assert entries                                   # the compiled programs were written
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert second.returncode == 0 and json.loads(second.stdout) == json.loads(first.stdout)
    assert set(os.listdir(cache / "jax")) == entries   # reused: nothing new to compile
    off = subprocess.run(cmd[:-2] + ["--no-cache"], capture_output=True, text=True, timeout=600, env=env)
    assert off.returncode == 0 and "compilation cache: off" in off.stderr


def test_a_failing_plot_loses_no_result(tmp_path, capsys, monkeypatch):
    from mpnc_jax import plots

    def broken(*a, **k):
        raise RuntimeError("no fonts today")
    monkeypatch.setattr(plots, "plot_path_3d", broken)
    out = tmp_path / "run"
    assert cli.main(["fly", "--controller", "lq-heading", "--out", str(out), "--no-cache", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: could not write path3d_lq-heading.png" in err and "no fonts today" in err
    assert json.loads((out / "result.json").read_text())["controller"] == "lq-heading"
    assert (out / "trajectory_lq-heading.npz").exists() and (out / "controls_lq-heading.png").exists()


@pytest.mark.parametrize("argv,msg", [
    (["fly", "--controller", "mpnc", "--horizon", "3", "--update", "5"], "--horizon (3) must be >= --update (5)"),
    (["fly", "--controller", "mpnc", "--alpha", "1.5"], "--alpha must lie in [0, 1]"),
    (["fly", "--controller", "mpnc", "--lr", "0"], "--lr must be > 0"),
    (["fly", "--controller", "sdre", "--speed", "-3"], "--speed must lie in (0, 52.6] ft/s"),
    (["fly", "--controller", "sdre", "--speed", "1e6"], "peaks at 52.6 ft/s"),
    (["fly", "--controller", "sdre", "--speed", "nan"], "--speed must lie in"),
    (["fly", "--controller", "pid"], "invalid choice: 'pid'"),
    (["fly", "--controller", "mpnc", "--level", "7"], "invalid choice: '7'"),
    (["compare", "--controllers", ""], "--controllers: empty list"),
    (["compare", "--controllers", "sdre,pid"], "unknown name(s) pid; choose from lq, lq-heading, sdre, mpnc"),
    (["compare", "--controllers", "sdre,sdre"], "repeated name(s) sdre"),
    (["compare", "--speed", "0"], "--speed must lie in (0, 52.6]"),
    (["sweep", "--speeds", ""], "--speeds: empty"),
    (["sweep", "--speeds", "abc"], "'abc' is not a number"),
    (["sweep", "--speeds", "10,"], "empty item in '10,'"),
    (["sweep", "--speeds", "-5,10"], "got -5.0"),
    (["sweep", "--speeds", "10:5:1"], "HI >= LO"),
    (["sweep", "--speeds", "5:60:5"], "got 55.0"),
    (["sweep", "--controllers", ""], "--controllers: empty list"),
    (["sweep", "--controllers", "mpnc"], "unknown name(s) mpnc; choose from lq, lq-heading, sdre"),
    (["trim", "--altitude", "nan"], "--altitude must lie in [0, 20000] ft"),
    (["trim", "--speed", "1e6"], "--speed must lie in [0, 250] ft/s"),
    (["trim", "--speed", "-1"], "--speed must lie in [0, 250] ft/s"),
    (["montecarlo", "--controller", "sdre", "--n", "0", "--out", "{tmp}/mc"], "--n must be positive"),
    (["montecarlo", "--controller", "sdre", "--n", "2", "--wind", "gale", "--out", "{tmp}/mc"],
     "--wind: unknown name(s) gale"),
    (["montecarlo", "--controller", "sdre", "--n", "2", "--uncertainty", "-1", "--out", "{tmp}/mc"],
     "--uncertainty must be finite and >= 0"),
    (["montecarlo", "--controller", "sdre", "--n", "2"], "the following arguments are required: --out"),
    (["fly", "--controller", "sdre", "--out", "{file}"], "exists and is not a directory"),
    (["fly", "--controller", "sdre", "--out", "/proc/mpnc-cannot-write-here"], "cannot write there"),
    (["montecarlo", "--controller", "sdre", "--n", "2", "--out", "{file}/mc"], "cannot write there"),
])
def test_bad_arguments_fail_with_one_line_before_any_work(argv, msg, tmp_path, capsys, no_work):
    f = tmp_path / "a-file"
    f.write_text("x")
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{file}", str(f)) for a in argv]
    assert cli.main(argv) == cli.EXIT_USAGE
    cap = capsys.readouterr()
    assert msg in cap.err
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"mpnc {argv[0]}: error: "), cap.err
    assert cap.out == ""


@pytest.mark.parametrize("argv,hoists", [
    (["trim", "--altitude", "nan"], True),
    (["fly", "--controller", "sdre", "--speed", "-3"], True),
    (["compare", "--controllers", ""], True),
    (["sweep", "--speeds", "abc"], False),
    (["montecarlo", "--controller", "sdre", "--n", "2", "--wind", "gale", "--out", "{tmp}/mc"], False),
])
def test_only_the_single_flight_commands_set_xla_cpu_hoisting(argv, hoists, tmp_path, monkeypatch, no_work):
    from mpnc_jax import xla_cpu as module

    calls = []
    monkeypatch.setattr(module, "hoist_small_loops", lambda *a, **k: calls.append(a) or None)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert cli.main(argv) == cli.EXIT_USAGE
    assert bool(calls) == hoists


def test_the_entry_point_prints_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mpnc_jax.cli", "sweep", "--speeds", "abc"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == "mpnc sweep: error: --speeds: 'abc' is not a number"


def test_montecarlo_says_when_its_flights_are_identical(tmp_path, capsys, no_work):
    with pytest.raises(WorkStarted):
        cli.main(["montecarlo", "--controller", "sdre", "--n", "8", "--out", str(tmp_path / "mc")])
    assert "all 8 flights are identical" in capsys.readouterr().err
    with pytest.raises(WorkStarted):
        cli.main(["montecarlo", "--controller", "sdre", "--n", "8", "--wind", "light", "--out", str(tmp_path / "mc")])
    assert "identical" not in capsys.readouterr().err


def test_cache_location_follows_flag_and_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("MPNC_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg0"))
    assert cli.default_cache_dir() == str(tmp_path / "xdg0" / "mpnc_jax")
    monkeypatch.setenv("MPNC_CACHE_DIR", str(tmp_path / "env-cache"))
    assert cli.default_cache_dir() == str(tmp_path / "env-cache")
    for off in ("off", "0", ""):
        monkeypatch.setenv("MPNC_CACHE_DIR", off)
        assert cli.default_cache_dir() is None
    monkeypatch.delenv("MPNC_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.default_cache_dir() == str(tmp_path / "xdg" / "mpnc_jax")


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return {}


def test_every_flag_has_help_and_shows_its_default():
    parser = cli.build_parser()
    subs = _subparsers(parser)
    assert set(subs) == {"trim", "fly", "compare", "sweep", "montecarlo"}
    for name, sub in subs.items():
        text = sub.format_help()
        assert "exit status" in text
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"mpnc {name} {action.option_strings}: no help text"
            shown = sub._get_formatter()._get_help_string(action)
            if action.default not in (None, False) and not action.required:
                assert "default" in shown, f"mpnc {name} {action.option_strings}: default not shown"


@pytest.mark.parametrize("name", ["riccati", "flight", "mpnc", "levels", "grid", "peers", "montecarlo", "startup"])
def test_benchmark_help_says_what_it_measures(name, capsys):
    from benchmarks.__main__ import REGISTRY, main

    with pytest.raises(SystemExit) as ex:
        main([name, "--help"])
    assert ex.value.code == 0
    text = capsys.readouterr().out
    assert f"python -m benchmarks {name}" in text
    doc = __import__(REGISTRY[name], fromlist=["_"]).__doc__.strip().splitlines()[0]
    assert doc in text                       # what it measures, from the module's own docstring
    assert "--quick" in text and "--out" in text


def test_training_divergence_is_reported_not_silent():
    ok = cli.training_health({"train_costs": np.array([[10.0, 8.0], [7.0, 6.0]]),
                              "train_ok": np.ones((2, 2), bool)})
    assert not ok["diverged"] and ok["warnings"] == [] and ok["skipped_epochs"] == 0
    bad = cli.training_health({"train_costs": np.array([[10.0, 8.0], [3e5, np.nan]]),
                               "train_ok": np.array([[True, True], [True, False]])})
    assert bad["diverged"] and bad["skipped_epochs"] == 1 and bad["nonfinite_costs"] == 1
    assert bad["cost_growth"] == pytest.approx(3e4)
    assert any("skipped" in w for w in bad["warnings"]) and any("grew" in w for w in bad["warnings"])


def test_sweep_defaults_follow_the_system(capsys, no_work):
    assert cli.main(["sweep", "--system", "cartpole"]) == cli.EXIT_USAGE
    assert "has no target-speed parameter" in capsys.readouterr().err
    assert cli.main(["sweep", "--system", "quadrotor", "--controllers", "mpnc"]) == cli.EXIT_USAGE
    assert "unknown name(s) mpnc" in capsys.readouterr().err
    with pytest.raises(WorkStarted):    # the quadrotor's own feedback laws are the default list
        cli.main(["sweep", "--system", "quadrotor", "--speeds", "1,2"])


def test_a_placeholder_that_fails_costs_nothing_but_the_work_ahead(tmp_path, capsys):
    from mpnc_jax import registry

    def broken():
        raise RuntimeError("no placeholder today")
    cartpole = registry.get("cartpole")
    registry.register(registry.System(name="placeholder-broken-test", description="its placeholder fails",
                                      scenario=cartpole.scenario, placeholder=broken))
    out = tmp_path / "run"
    assert cli.main(["fly", "--system", "placeholder-broken-test", "--controller", "lq", "--out", str(out),
                     "--no-cache", "--quiet"]) == cli.EXIT_OK
    assert "no placeholder today" not in capsys.readouterr().err
    assert json.loads((out / "result.json").read_text())["controller"] == "lq"
    cli._last_ahead.join(60)
    assert str(cli._last_ahead.error) == "no placeholder today"   # kept (and logged), not raised


FAILING_SETUP = """
import dataclasses
from mpnc_jax import registry

def failing(speed=20.0, status=None):
    raise ValueError("set-up failed on purpose")

SYSTEM = dataclasses.replace(registry.get("helicopter"), name="failing-setup-test", scenario=failing)
"""


def test_a_failing_setup_exits_without_waiting_for_the_compile_ahead(tmp_path):
    """The helicopter's placeholder flight is compiling in a thread when the set-up fails: the
    program exits with the error at once (JAX logs no finished compile of the flight)."""
    (tmp_path / "failing_setup_sys.py").write_text(FAILING_SETUP)
    env = {**os.environ, "JAX_LOG_COMPILES": "1",
           "PYTHONPATH": os.pathsep.join([str(tmp_path)] + [x for x in [os.environ.get("PYTHONPATH")] if x])}
    p = subprocess.run([sys.executable, "-m", "mpnc_jax.cli", "fly", "--system", "failing_setup_sys:SYSTEM",
                        "--controller", "sdre", "--no-cache"], capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == cli.EXIT_FAILED, p.stderr[-2000:]
    assert "mpnc fly: error: set-up failed on purpose" in p.stderr
    assert "compilation of jit(fly_scan)" not in p.stderr, p.stderr[-2000:]


def test_a_failure_while_running_is_one_line_and_exit_1(capsys):
    from mpnc_jax import registry

    def broken(status=None):
        raise ValueError("LQ design failed: (Phi, Gamma) at x_design is not stabilizable")
    registry.register(registry.System(name="broken-test", description="fails in set-up", scenario=broken))
    assert cli.main(["fly", "--system", "broken-test", "--controller", "sdre", "--no-cache", "--quiet"]) == cli.EXIT_FAILED
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["mpnc fly: error: LQ design failed: (Phi, Gamma) at x_design is not stabilizable"]


def test_montecarlo_outputs_for_a_plant_with_a_one_dimensional_position(tmp_path):
    import mpnc_jax
    from mpnc_jax import registry
    from mpnc_jax.montecarlo import run_montecarlo, write_outputs
    from mpnc_jax.scenario import make_controller

    mpnc_jax.enable_x64()
    sc = registry.get("cartpole").build()
    res = run_montecarlo(sc, make_controller("sdre", sc), 2, n_steps=20)
    files = write_outputs(str(tmp_path), {"none": res}, {"system": "cartpole"})
    names = {os.path.basename(f) for f in files}
    assert {"montecarlo.json", "montecarlo.csv", "mc_cost_hist.png", "mc_crash_rate.png"} <= names
    assert "mc_paths.png" not in names                 # no planar position: no north-east plot
    assert json.loads((tmp_path / "montecarlo.json").read_text())["meta"]["system"] == "cartpole"
