"""The cart-pole with soft walls (Marcucci & Tedrake 2019, as the CoCo authors ran it), built
from the corrected model: the force-sign and force-bound rows hold for both walls (the
authors' data from mid-2020 to late 2021 had them for the right wall only)."""

from coco_core.systems import register
from coco_core.systems.cartpole.config import CartPoleConfig
from coco_core.systems.cartpole.system import CartPole
from coco_core.systems.cartpole.verify import verify_trajectory

register("cartpole", CartPole)

__all__ = ["CartPole", "CartPoleConfig", "verify_trajectory"]
