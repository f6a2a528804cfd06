"""The `mpnc` command line, in-process (shares the cached hover plant with other tests)."""
import json

import numpy as np
import pytest

from mpnc_jax import cli


def test_trim_json_has_the_documented_keys(capsys):
    assert cli.main(["trim", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for k in ("controls_deg", "theta_deg", "phi_deg", "lambda0", "power_hp"):
        assert k in rep
    assert set(rep["controls_deg"]) >= {"theta0", "theta1c", "theta1s", "thetaT"}
    # hover trim inside the paper's limits and the H-60 attitude band
    assert all(abs(v) < 20 for k, v in rep["controls_deg"].items() if k != "thetaT")
    assert 3 < rep["theta_deg"] < 6 and -4 < rep["phi_deg"] < -1


def test_fly_sdre_writes_result_trajectory_and_plots(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["fly", "--controller", "sdre", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "sdre" in text and "cost" in text
    res = json.loads((out / "result.json").read_text())
    for k in ("controller", "speed_ftps", "cost", "crashed", "crash_time_s", "rms_position_error_ft",
              "max_position_error_ft", "control_effort", "wall_seconds"):
        assert k in res, k
    assert res["controller"] == "sdre" and res["speed_ftps"] == 20.0
    traj = np.load(out / "trajectory_sdre.npz")
    assert traj["s"].shape[1] == 26 and traj["u"].shape[1] == 4
    # the cost in the JSON is the sum of the per-sample costs saved in the trajectory
    assert res["cost"] == pytest.approx(float(traj["cost"].sum()), rel=1e-12)
    for png in ("path3d_sdre.png", "controls_sdre.png"):
        assert (out / png).stat().st_size > 10_000


@pytest.mark.parametrize("argv,msg", [
    (["fly", "--controller", "mpnc", "--horizon", "3", "--update", "5"], "horizon"),
    (["fly", "--controller", "mpnc", "--alpha", "1.5"], "alpha"),
    (["fly", "--controller", "sdre", "--speed", "-3"], "speed"),
    (["fly", "--controller", "pid"], "invalid choice"),
    (["fly", "--controller", "mpnc", "--level", "7"], "invalid choice"),
])
def test_bad_arguments_fail_before_compiling(argv, msg, capsys):
    with pytest.raises(SystemExit) as ex:
        cli.main(argv)
    assert ex.value.code == 2
    assert msg in capsys.readouterr().err
