"""Units: SI inside, angles in radians; what a person reads is in degrees."""
from __future__ import annotations

import math

DEG = math.pi / 180.0            # radians per degree: x_deg * DEG is in rad, x_rad / DEG in deg
RAD_TO_DEG = 180.0 / math.pi     # degrees per radian (a product, not a quotient by DEG: the metrics' rounding)
