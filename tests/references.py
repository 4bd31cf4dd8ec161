"""Independent references for the rod model. Nothing here uses torchcont.

* Bisshopp & Drucker (1945): large deflection of a cantilever under a perpendicular tip load P,
  computed here by quadrature of the elastica, and tabulated values (as reprinted by
  K. Mattiasson, Int. J. Numer. Meth. Eng. 17 (1981), Table I) to check the quadrature.
* Self-weight cantilever: the planar elastica under a uniform load, by scipy's solve_bvp.
* Constant-curvature arc under a pure end moment; linear (Euler–Bernoulli) beam theory.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.integrate import IntegrationWarning, quad, solve_bvp
from scipy.optimize import brentq

# α = PL²/EI → (vertical tip deflection δ_v/L, horizontal shortening (L − x_tip)/L)
BISSHOPP_DRUCKER_TABLE = {
    1.0: (0.30172, 0.05643),
    2.0: (0.49346, 0.16064),
    3.0: (0.60325, 0.25442),
    5.0: (0.71379, 0.38763),
    10.0: (0.81061, 0.55500),
}


def tip_loaded_cantilever(alpha: float) -> tuple[float, float, float]:
    """Elastica of a cantilever with a tip load perpendicular to its undeformed axis.

    With θ the slope and θ0 its tip value, EIθ'²/2 = P(sin θ0 − sin θ). Substituting
    u² = sin θ0 − sin θ removes the end singularity:
        √α = √2 ∫₀^{√s0} du / cos θ(u),   δ_v/L = √(2/α) ∫₀^{√s0} sin θ(u) du / cos θ(u),
    x_tip/L = √(2 sin θ0 / α), with s0 = sin θ0, sin θ(u) = s0 − u².

    Returns:
        (δ_v/L, (L − x_tip)/L, θ0 in rad).
    """

    def length(theta0: float) -> float:
        s0 = math.sin(theta0)
        warnings.simplefilter("ignore", IntegrationWarning)  # brentq probes θ0 → π/2; checked vs the table
        val, _ = quad(
            lambda u: 1.0 / math.sqrt(1.0 - (s0 - u * u) ** 2),
            0.0,
            math.sqrt(s0),
            epsabs=1e-13,
            epsrel=1e-11,
            limit=200,
        )
        return math.sqrt(2.0) * val

    theta0 = brentq(lambda t: length(t) - math.sqrt(alpha), 1e-9, math.pi / 2 - 1e-6, xtol=1e-15)
    s0 = math.sin(theta0)
    val, _ = quad(
        lambda u: (s0 - u * u) / math.sqrt(1.0 - (s0 - u * u) ** 2),
        0.0,
        math.sqrt(s0),
        epsabs=1e-13,
        epsrel=1e-11,
        limit=200,
    )
    dv = math.sqrt(2.0 / alpha) * val
    x = math.sqrt(2.0 * s0 / alpha)
    return dv, 1.0 - x, theta0


def self_weight_cantilever(beta: float) -> tuple[float, float]:
    """Horizontal cantilever under its own weight w, β = wL³/EI, by a boundary-value solve.

    θ' = M, M' = −β(1 − s)cos θ, x' = cos θ, z' = −sin θ on s ∈ [0, 1] (units of L, EI/L),
    θ(0) = x(0) = z(0) = 0, M(1) = 0.

    Returns:
        (x_tip/L, z_tip/L), z positive up (so z_tip < 0).
    """

    def f(s, y):
        th, M, x, z = y
        return np.vstack((M, -beta * (1.0 - s) * np.cos(th), np.cos(th), -np.sin(th)))

    def bc(y0, y1):
        return np.array([y0[0], y0[2], y0[3], y1[1]])

    s = np.linspace(0.0, 1.0, 201)
    y = np.zeros((4, s.size))
    y[2] = s
    sol = solve_bvp(f, bc, s, y, tol=1e-10, max_nodes=200000)
    if not sol.success:
        raise RuntimeError(sol.message)
    return float(sol.y[2, -1]), float(sol.y[3, -1])


def arc_under_end_moment(kappa: float, length: float) -> tuple[float, float]:
    """Tip of a planar arc of curvature κ starting along +x, bending towards −z: (x, z)."""
    return math.sin(kappa * length) / kappa, -(1.0 - math.cos(kappa * length)) / kappa


def linear_tip_deflection(P: float, L: float, EI: float) -> float:
    """Euler–Bernoulli tip deflection of a cantilever under a tip load: PL³/(3EI)."""
    return P * L**3 / (3.0 * EI)


# Tolerances of the validation tests, as fractions of the robot length L (issue #2's targets).
TIP_TOLERANCE = {20: 1e-3, 40: 5e-4}
