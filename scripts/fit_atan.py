"""Recomputes the polynomial of `atan2_first_quadrant` (crates/abot-kinematics/src/rotation.rs).

atan(u) = u + u·z·P(z) with z = u² and |u| ≤ tan(π/8); P interpolates (atan(√z)/√z − 1)/z at
the 11 Chebyshev nodes of [0, tan²(π/8)], solved in 50-digit arithmetic (mpmath, which ships
with sympy) and rounded to doubles. Prints the coefficients, lowest degree first, and the worst
relative error of the double-precision evaluation over a dense grid.
"""

import mpmath as mp
import numpy as np

mp.mp.dps = 50
N = 11


def target(z):
    if z == 0:
        return mp.mpf(-1) / 3
    r = mp.sqrt(z)
    return (mp.atan(r) / r - 1) / z


def main() -> None:
    k = mp.tan(mp.pi / 8)
    zmax = k * k
    nodes = [zmax / 2 * (1 + mp.cos(mp.pi * (j + 0.5) / N)) for j in range(N)]
    a = mp.matrix([[z**i for i in range(N)] for z in nodes])
    coef = [float(c) for c in mp.lu_solve(a, mp.matrix([target(z) for z in nodes]))]
    worst = 0.0
    for u in np.linspace(-float(k), float(k), 4001)[1:]:
        z = u * u
        p = 0.0
        for c in reversed(coef):
            p = p * z + c
        exact = mp.atan(mp.mpf(u))
        if exact != 0:
            worst = max(worst, float(abs((mp.mpf(u + u * z * p) - exact) / exact)))
    for c in coef:
        print(repr(c))
    print(f"worst relative error {worst:.3g}")


if __name__ == "__main__":
    main()
