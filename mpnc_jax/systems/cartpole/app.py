"""The cart-pole's registration with the CLI and the benchmarks (``--system cartpole``)."""
from __future__ import annotations

from mpnc_jax.registry import System


def _scenario(status=None):
    from mpnc_jax.systems.cartpole.scenario import cartpole_scenario

    return cartpole_scenario(status=status)


SYSTEM = System(
    name="cartpole",
    description="cart-pole (4 states, force input) balancing while the cart tracks a sine",
    scenario=_scenario,
    controllers=("lq", "sdre", "mpnc"),
)
