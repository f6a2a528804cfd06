"""Experiment, not a shipped configuration: the SDRE batch ratio with an *uncertified* DARE.

``python -m benchmarks.experiment_uncertified [DEVICES]`` (default 1) flies the 20 ft/s
SDRE test flight once and as a vmapped batch of 64 (``benchmarks.flight`` rows) after
monkeypatching this process's Riccati solver to its cheapest doubling-only form: no
Newton refinement step (``riccati.NEWTON_STEPS = 0``) and no spectral-radius squarings
(the certificate's rho forced to 0). It bounds what any cheapening of the certified
solve can do for issue 3's batch-ratio goal (RESULTS.md, session 3): the single flight
gets faster too, so the ratio barely moves.
"""
from __future__ import annotations

import sys


def main(devices: int = 1) -> dict:
    import jax

    jax.config.update("jax_num_cpu_devices", int(devices))
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from mpnc_jax.linalg import riccati as ric

    ric.NEWTON_STEPS = 0
    ric.spectral_radius = lambda M, **_: jnp.zeros((), M.dtype)

    from benchmarks.flight import batch_row, single_row
    from mpnc_jax.systems.helicopter.scenario import helicopter_scenario

    sc = helicopter_scenario(20.0)
    one = single_row(sc, None, 5)
    batch = batch_row(sc, None, 64, 3)
    ratio = one["median_s"] / batch["per_flight_s"]
    print(f"uncertified DARE, {devices} device(s): single flight {one['median_s']:.4f} s (cost {one['cost']:.1f}); "
          f"batch of 64 {batch['per_flight_s'] * 1e3:.2f} ms per flight; ratio {ratio:.2f}")
    return {"single_s": one["median_s"], "per_flight_s": batch["per_flight_s"], "ratio": ratio}


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1)
