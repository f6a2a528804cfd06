"""``mpnc`` command line: trim, fly, compare, sweep, montecarlo.

    mpnc trim [--speed FT_S] [--altitude FT] [--json]
    mpnc fly --controller {lq,lq-heading,sdre,mpnc} [--speed FT_S] [--out DIR] [MPNC options]
    mpnc compare [--controllers sdre,mpnc] [--speed FT_S] [--out DIR] [MPNC options]
    mpnc sweep [--controllers lq,lq-heading,sdre] [--speeds 6:30:2] [--out DIR]
    mpnc montecarlo --controller C --n N --wind LEVEL[,LEVEL] --uncertainty S --out DIR
    mpnc montecarlo --controller C --n N --wind {none,light,moderate,severe}[,...] --uncertainty SCALE
                    --seed S [--chunk M] [--steps K] --out DIR [MPNC options]

All commands run in float64 (the CLI turns on ``jax_enable_x64`` at start-up).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time


def _x64():
    import mpnc_jax

    mpnc_jax.enable_x64()


def _add_mpnc_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("MPNC options (controller mpnc)")
    g.add_argument("--level", default="3", choices=["accurate", "1", "2", "3", "4"],
                   help="Jacobian strategy / simplification level (default 3)")
    g.add_argument("--hidden", type=int, default=200, help="hidden neurons (default 200)")
    g.add_argument("--horizon", type=int, default=25, help="horizon N in samples (default 25)")
    g.add_argument("--update", type=int, default=5, help="update interval in samples (default 5)")
    g.add_argument("--epochs", type=int, default=10, help="training epochs per update (default 10)")
    g.add_argument("--alpha", type=float, default=0.7, help="NN share alpha in [0, 1] (default 0.7)")
    g.add_argument("--no-cost-to-go", action="store_true", help="drop the SDRE cost-to-go e'P(x)e")
    g.add_argument("--seed", type=int, default=0, help="PRNG seed of the network initialization")


def _mpnc_options(a) -> dict:
    return dict(level=a.level, hidden=a.hidden, horizon=a.horizon, update=a.update, epochs=a.epochs,
                alpha=a.alpha, cost_to_go=not a.no_cost_to_go, seed=a.seed)


def cmd_trim(a) -> int:
    _x64()
    from mpnc_jax.systems.helicopter.params import HelicopterParams
    from mpnc_jax.systems.helicopter.trim import trim_report

    rep = trim_report(HelicopterParams(), a.speed, a.altitude)
    if a.json:
        print(json.dumps(rep, indent=2))
        return 0 if rep["converged"] else 1
    c = rep["controls_deg"]
    f = rep["flapping_deg"]
    print(f"Trim at {rep['speed_ftps']:.1f} ft/s, {rep['altitude_ft']:.0f} ft  "
          f"(converged: {rep['converged']}, residual {rep['residual_norm']:.1e})")
    print(f"  controls [deg]  theta0(0.75R) {c['theta0']:7.3f}  theta1c {c['theta1c']:7.3f}  "
          f"theta1s {c['theta1s']:7.3f}  thetaT {c['thetaT']:7.3f}")
    print(f"  attitude [deg]  theta {rep['theta_deg']:7.3f} (nose up +)  phi {rep['phi_deg']:7.3f} (right wing down +)")
    print(f"  flapping [deg]  beta0 {f['beta0']:7.3f}  beta1c {f['beta1c']:7.3f}  beta1s {f['beta1s']:7.3f}")
    print(f"  inflow          lambda0 {rep['lambda0']:.5f}  (momentum sqrt(CT/2) {rep['lambda0_momentum']:.5f})  "
          f"lambda1c {rep['lambda1c']:.5f}  lambda1s {rep['lambda1s']:.5f}")
    print(f"  power           {rep['power_hp']:.0f} hp (main {rep['power_main_hp']:.0f}, tail {rep['power_tail_hp']:.0f})  "
          f"thrust main {rep['thrust_main_lb']:.0f} lb, tail {rep['thrust_tail_lb']:.0f} lb")
    return 0 if rep["converged"] else 1


def _fly_one(name, sc, out_dir, mpnc_opts, progress=True, quiet=False):
    import numpy as np

    from mpnc_jax.flight import fly, flight_metrics
    from mpnc_jax.scenarios import flight_spec, make_controller

    ctrl = make_controller(name, sc, **(mpnc_opts if name == "mpnc" else {}))
    spec = flight_spec(sc, ctrl)
    chunked = name == "mpnc"
    t0 = time.perf_counter()
    import jax

    key = jax.random.PRNGKey(int(mpnc_opts.get("seed", 0)))
    res = fly(spec, sc.s0, key, progress=(f"{name}" if (chunked and progress) else False), jit_whole=not chunked)
    wall = time.perf_counter() - t0
    m = flight_metrics(res.records, res.final, sc.plant.dt, sc.plant.u_limits, pos_index=(9, 10, 11))
    m.update({"controller": name, "speed_ftps": float(sc.task.path.speed),
              "wall_seconds": wall, "run_seconds": res.wall_seconds, "compile_seconds": res.compile_seconds,
              "n_steps": sc.n_steps, "dt_s": sc.plant.dt})
    if name == "mpnc":
        m["mpnc"] = dict(mpnc_opts)
        lat = np.asarray(res.update_seconds)
        m["update_latency_s"] = {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                                 "max": float(lat.max()), "n": int(lat.size)}
        m["real_time_factor"] = float(sc.n_steps * sc.plant.dt / res.wall_seconds)
        pi = res.plan_info
        if isinstance(pi, dict) and "train_cost_first" in pi:
            m["training_cost_per_update"] = {"first_epoch": np.asarray(pi["train_cost_first"]).tolist(),
                                             "last_epoch": np.asarray(pi["train_cost_last"]).tolist()}
    if out_dir:
        _save(out_dir, name, sc, res, m)
    return res, m


def _target_positions(sc, t):
    """Target NED positions (len(t), 3) ft at times ``t`` (s), one vmapped call."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    return np.asarray(jax.vmap(lambda tt: sc.task.path.target(tt)[0])(jnp.asarray(t)))


def _save(out_dir, name, sc, res, m):
    import numpy as np

    from mpnc_jax import plots

    os.makedirs(out_dir, exist_ok=True)
    r = res.records
    t = np.asarray(r.k) * sc.plant.dt
    tgt = _target_positions(sc, t)
    np.savez_compressed(os.path.join(out_dir, f"trajectory_{name}.npz"), t=t, s=np.asarray(r.s), x=np.asarray(r.x),
                        x_des=np.asarray(r.x_des), e=np.asarray(r.e), u=np.asarray(r.u), c=np.asarray(r.c),
                        cost=np.asarray(r.cost), scored=np.asarray(r.scored), target_pos=tgt)
    sc_ = np.asarray(r.scored)
    pos = np.asarray(r.x)[:, 9:12][sc_]
    plots.plot_path_3d({name: pos}, tgt, os.path.join(out_dir, f"path3d_{name}.png"),
                       title=f"{name} at {float(sc.task.path.speed):.0f} ft/s",
                       waypoints=np.asarray(sc.task.path.waypoints))
    plots.plot_controls(t[sc_], {name: np.asarray(r.c)[sc_]}, np.rad2deg(np.asarray(sc.plant.u_limits)),
                        os.path.join(out_dir, f"controls_{name}.png"), title=f"Commanded controls, {name}")
    with open(os.path.join(out_dir, f"result_{name}.json"), "w") as fh:
        json.dump(m, fh, indent=2)


def _summary_table(rows: list[dict]) -> str:
    cols = [("controller", "controller", "{}"), ("cost", "cost", "{:.1f}"), ("crashed", "crashed", "{}"),
            ("crash_time_s", "crash t [s]", "{}"), ("rms_position_error_ft", "rms pos err [ft]", "{:.2f}"),
            ("max_position_error_ft", "max pos err [ft]", "{:.2f}"), ("control_effort", "effort [rad^2 s]", "{:.4f}"),
            ("run_seconds", "run [s]", "{:.2f}"), ("compile_seconds", "compile [s]", "{:.1f}")]
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    lines = [head, sep]
    for r in rows:
        vals = []
        for key, _, fmt in cols:
            v = r.get(key)
            vals.append("-" if v is None else (fmt.format(v) if not isinstance(v, bool) else str(v)))
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def cmd_fly(a) -> int:
    _x64()
    from mpnc_jax.scenarios import helicopter_scenario

    sc = helicopter_scenario(a.speed)
    _, m = _fly_one(a.controller, sc, a.out, _mpnc_options(a))
    print(_summary_table([m]))
    if m["crashed"]:
        print(f"\n{a.controller}: flight ended at t = {m['crash_time_s']:.2f} s: {m['crash_reason']}")
    if a.out:
        with open(os.path.join(a.out, "result.json"), "w") as fh:
            json.dump(m, fh, indent=2)
        print(f"\nwrote {a.out}/result.json, trajectory_{a.controller}.npz, path3d_{a.controller}.png, "
              f"controls_{a.controller}.png")
    return 0


def cmd_compare(a) -> int:
    _x64()
    import numpy as np

    from mpnc_jax import plots
    from mpnc_jax.scenarios import helicopter_scenario

    names = [n.strip() for n in a.controllers.split(",") if n.strip()]
    sc = helicopter_scenario(a.speed)
    rows, results = [], {}
    for n in names:
        res, m = _fly_one(n, sc, a.out, _mpnc_options(a))
        rows.append(m)
        results[n] = res
        print(f"  {n}: cost {m['cost']:.1f}, crashed {m['crashed']}, rms position error "
              f"{m['rms_position_error_ft']:.2f} ft, {m['wall_seconds']:.1f} s", file=sys.stderr)
    print(f"Paper test trajectory at {a.speed:g} ft/s, {sc.n_steps} samples of {sc.plant.dt} s\n")
    print(_summary_table(rows))
    for m in rows:
        if m.get("update_latency_s"):
            L = m["update_latency_s"]
            print(f"\n{m['controller']}: update latency median {L['median'] * 1e3:.0f} ms, p95 {L['p95'] * 1e3:.0f} ms "
                  f"(interval {m['mpnc']['update'] * sc.plant.dt * 1e3:.0f} ms); real-time factor "
                  f"{m['real_time_factor']:.2f}")
    if a.out:
        t = np.arange(sc.n_steps) * sc.plant.dt
        tgt = _target_positions(sc, t)
        paths = {n: np.asarray(r.records.x)[np.asarray(r.records.scored), 9:12] for n, r in results.items()}
        plots.plot_path_3d(paths, tgt, os.path.join(a.out, "path3d_compare.png"),
                           waypoints=np.asarray(sc.task.path.waypoints))
        plots.plot_controls(t, {n: np.asarray(r.records.c)[np.asarray(r.records.scored)] for n, r in results.items()},
                            np.rad2deg(np.asarray(sc.plant.u_limits)), os.path.join(a.out, "controls_compare.png"))
        pe = {n: np.linalg.norm(np.asarray(r.records.e)[np.asarray(r.records.scored), 9:12], axis=1)
              for n, r in results.items()}
        plots.plot_errors(t, pe, os.path.join(a.out, "errors_compare.png"))
        with open(os.path.join(a.out, "compare.json"), "w") as fh:
            json.dump(rows, fh, indent=2)
        print(f"\nwrote {a.out}/compare.json and plots")
    return 0


def _parse_speeds(s: str) -> list[float]:
    if ":" in s:
        lo, hi, st = (float(v) for v in s.split(":"))
        if st <= 0 or hi < lo:
            raise SystemExit("--speeds LO:HI:STEP needs STEP > 0 and HI >= LO")
        n = int(math.floor((hi - lo) / st + 1e-9)) + 1
        return [lo + i * st for i in range(n)]
    return [float(v) for v in s.split(",")]


def cmd_sweep(a) -> int:
    _x64()
    from mpnc_jax.sweep import speed_sweep

    names = [n.strip() for n in a.controllers.split(",") if n.strip()]
    speeds = _parse_speeds(a.speeds)
    table, first_fail = speed_sweep(names, speeds, out=a.out, progress=True)
    print(table)
    for n in names:
        ff = first_fail[n]
        print(f"{n}: first failure at {ff['speed_ftps']} ft/s ({ff['reason']})" if ff else
              f"{n}: no failure up to {max(speeds):g} ft/s")
    return 0


# --- montecarlo (mpnc_jax.montecarlo) ---------------------------------------------------------
def _add_montecarlo_parser(sub) -> None:
    m = sub.add_parser("montecarlo", help="Monte-Carlo flights in wind with plant-parameter uncertainty")
    # choices = mpnc_jax.montecarlo.MC_CONTROLLERS (not imported here: keeps `mpnc trim` light)
    m.add_argument("--controller", required=True, choices=["lq", "lq-heading", "sdre", "mpnc-frozen", "mpnc"])
    m.add_argument("--n", type=int, required=True, help="flights per wind level (> 0)")
    m.add_argument("--wind", default="none", help="none, light, moderate, severe, or a comma list of levels")
    m.add_argument("--uncertainty", type=float, default=0.0, help="parameter-uncertainty scale (default 0)")
    m.add_argument("--chunk", type=int, default=None, help="flights per compiled call (default: all N)")
    m.add_argument("--steps", type=int, default=None, help="samples per flight (default: the whole test path)")
    m.add_argument("--speed", type=float, default=20.0, help="target speed, ft/s (default 20)")
    m.add_argument("--out", required=True, help="directory for montecarlo.json/.csv and plots")
    _add_mpnc_options(m)
    m.set_defaults(fn=cmd_montecarlo)


def cmd_montecarlo(a) -> int:
    from mpnc_jax.systems.helicopter.wind import WIND_LEVELS

    levels = [w.strip() for w in a.wind.split(",") if w.strip()]
    bad = [w for w in levels if w not in WIND_LEVELS]
    if not levels or bad:
        raise SystemExit(f"mpnc montecarlo: unknown wind level(s) {bad or a.wind!r}; choose from {', '.join(WIND_LEVELS)}")
    if a.n <= 0:
        raise SystemExit(f"mpnc montecarlo: --n must be positive, got {a.n}")
    if a.chunk is not None and not (1 <= a.chunk <= a.n):
        raise SystemExit(f"mpnc montecarlo: --chunk must lie in [1, N={a.n}], got {a.chunk}")
    if not math.isfinite(a.uncertainty) or a.uncertainty < 0:
        raise SystemExit(f"mpnc montecarlo: --uncertainty must be finite and >= 0, got {a.uncertainty}")
    if a.steps is not None and a.steps < 1:
        raise SystemExit("mpnc montecarlo: --steps must be >= 1")
    if a.speed <= 0:
        raise SystemExit("mpnc montecarlo: --speed must be positive")
    _x64()
    from mpnc_jax.montecarlo import run_montecarlo, train_frozen_mpnc, write_outputs
    from mpnc_jax.scenarios import helicopter_scenario

    sc = helicopter_scenario(a.speed)
    opts = {k: v for k, v in _mpnc_options(a).items() if k != "seed"}
    frozen = None
    if a.controller == "mpnc-frozen":
        frozen = train_frozen_mpnc(sc, a.steps or sc.n_steps, a.seed, True, **opts)
    results = {}
    for w in levels:
        try:
            res = run_montecarlo(a.controller, a.n, w, a.uncertainty, a.seed, a.chunk, scenario=sc, n_steps=a.steps,
                                 mpnc_options=opts, frozen=frozen, progress=True)
        except ValueError as err:
            raise SystemExit(f"mpnc montecarlo: {err}") from None
        results[w] = res
        s = res.summary
        print(f"{a.controller} wind={w} uncertainty={a.uncertainty:g}: n={s['n']} crash rate "
              f"{100 * s['crash_rate']:.1f}% {s['crash_reasons'] or ''}; cost median {s['cost_all']['p50']:.1f} "
              f"(p5 {s['cost_all']['p5']:.1f}, p95 {s['cost_all']['p95']:.1f}); {res.wall_seconds:.1f} s")
    meta = {"controller": a.controller, "n": a.n, "wind": levels, "uncertainty": a.uncertainty, "seed": a.seed,
            "chunk": a.chunk, "steps": a.steps or sc.n_steps, "speed_ftps": a.speed,
            "mpnc": opts if a.controller.startswith("mpnc") else None}
    files = write_outputs(a.out, results, meta, waypoints=sc.task.path.waypoints)
    print("wrote " + ", ".join(files))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="mpnc", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("trim", help="trim the helicopter and print controls, attitude, flapping, inflow, power")
    t.add_argument("--speed", type=float, default=0.0, help="level forward speed, ft/s (default 0: hover)")
    t.add_argument("--altitude", type=float, default=100.0, help="altitude, ft (default 100)")
    t.add_argument("--json", action="store_true", help="print the report as JSON")
    t.set_defaults(fn=cmd_trim)

    f = sub.add_parser("fly", help="fly the paper's test trajectory with one controller")
    f.add_argument("--controller", required=True, choices=["lq", "lq-heading", "sdre", "mpnc"])
    f.add_argument("--speed", type=float, default=20.0, help="target speed, ft/s (default 20)")
    f.add_argument("--out", default=None, help="directory for result.json, trajectory .npz and PNG plots")
    _add_mpnc_options(f)
    f.set_defaults(fn=cmd_fly)

    c = sub.add_parser("compare", help="fly several controllers on the test trajectory, side by side")
    c.add_argument("--controllers", default="sdre,mpnc", help="comma-separated (default sdre,mpnc)")
    c.add_argument("--speed", type=float, default=20.0)
    c.add_argument("--out", default=None)
    _add_mpnc_options(c)
    c.set_defaults(fn=cmd_compare)

    s = sub.add_parser("sweep", help="find the target speed at which each controller first fails")
    s.add_argument("--controllers", default="lq,lq-heading,sdre")
    s.add_argument("--speeds", default="6:40:2", help="LO:HI:STEP or a comma list, ft/s (default 6:40:2)")
    s.add_argument("--out", default=None)
    s.set_defaults(fn=cmd_sweep)

    _add_montecarlo_parser(sub)

    a = p.parse_args(argv)
    if getattr(a, "alpha", None) is not None and not (0.0 <= a.alpha <= 1.0):
        p.error("--alpha must lie in [0, 1]")
    if getattr(a, "speed", None) is not None and not (math.isfinite(a.speed) and a.speed >= 0):
        p.error("--speed must be a finite, non-negative number")
    if a.cmd in ("fly", "compare") and a.speed <= 0:
        p.error("--speed must be positive for a flight")
    for k in ("hidden", "horizon", "update", "epochs"):
        if getattr(a, k, 1) is not None and getattr(a, k, 1) < 1:
            p.error(f"--{k} must be >= 1")
    if getattr(a, "horizon", None) is not None and a.horizon < a.update:
        p.error("--horizon must be >= --update")
    return a.fn(a)


if __name__ == "__main__":
    sys.exit(main())
