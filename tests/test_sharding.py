"""Sharded Monte-Carlo batches: the same flights on 1 and on 4 (forced host) devices.

The 4-device run happens in a subprocess (``XLA_FLAGS`` must be set before jax
is imported); the scenario is pickled to it so it skips the trim. 6 flights in
chunks of 3 on 4 devices: every chunk is padded 3 -> 4 and trimmed.
"""
import json
import os
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mpnc_jax.montecarlo import run_montecarlo
from mpnc_jax.scenario import make_controller
from mpnc_jax.systems.helicopter.disturbed import helicopter_perturbation
from mpnc_jax.systems.helicopter.scenario import helicopter_scenario
from mpnc_jax.sharding import batch_mesh, pad_batch, padded_size

N_STEPS = 40
KEYS = ("cost", "rms_position_error", "max_position_error", "control_effort", "saturation_time_s",
        "crash_code", "crash_step", "pert_mass", "pert_Iyy")

CHILD = textwrap.dedent("""
    import json, pickle, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_numpy_rank_promotion", "raise")
    from mpnc_jax.montecarlo import run_montecarlo
    from mpnc_jax.scenario import make_controller
    from mpnc_jax.sharding import batch_mesh
    from mpnc_jax.systems.helicopter.disturbed import helicopter_perturbation
    assert len(jax.devices()) == 4, jax.devices()
    sc = pickle.load(open(sys.argv[1], "rb"))
    mesh = batch_mesh()
    res = run_montecarlo(sc, make_controller("lq", sc), 6, helicopter_perturbation(sc, "moderate", 1.0), seed=0,
                         chunk=3, mesh=mesh, n_steps=%d)
    print("RESULT" + json.dumps({"rows": res.rows, "paths": res.paths.tolist(), "n_dev": int(mesh.devices.size)}))
""" % N_STEPS)


def test_pad_and_trim_helpers():
    mesh = batch_mesh()
    d = mesh.devices.size
    assert padded_size(6, mesh) % d == 0 and padded_size(6, mesh) >= 6
    a = np.arange(6.0).reshape(3, 2)
    p = pad_batch({"a": a}, 5)["a"]
    np.testing.assert_array_equal(p[:3], a)
    np.testing.assert_array_equal(p[3:], np.repeat(a[-1:], 2, axis=0))
    with pytest.raises(ValueError):
        pad_batch(a, 2)


def test_one_vs_four_devices_identical(tmp_path):
    sc = helicopter_scenario(20.0)
    # on this process' devices (1 CPU); chunks of 4 = the shapes of tests/test_montecarlo.py (cached program)
    ref = run_montecarlo(sc, make_controller("lq", sc), 6, helicopter_perturbation(sc, "moderate", 1.0), seed=0,
                         chunk=4, n_steps=N_STEPS)
    f = tmp_path / "sc.pkl"
    with open(f, "wb") as fh:
        pickle.dump(sc, fh)
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")   # the session's XLA_FLAGS kept (conftest.py)
    out = subprocess.run([sys.executable, "-c", CHILD, str(f)], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT"))
    got = json.loads(line[len("RESULT"):])
    assert got["n_dev"] == 4 and len(got["rows"]) == 6
    for r1, r4 in zip(ref.rows, got["rows"]):
        for k in KEYS:
            # stated tolerance: 1e-12 relative. Not bitwise: XLA vectorizes a per-device batch of 1
            # differently from a batch of 4 (reductions, paths); observed max 7e-16 relative (a few ulp)
            np.testing.assert_allclose(r4[k], r1[k], rtol=1e-12, atol=0, err_msg=k)
    np.testing.assert_allclose(np.asarray(got["paths"]), ref.paths, rtol=1e-12, atol=1e-12, equal_nan=True)
