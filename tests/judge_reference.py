"""An independent dense reference of the executed needle motion, for the judge's tests.

The tip is integrated with ``scipy.integrate.solve_ivp`` from the needle ODE (``p' = R e_x``,
``R' = R [omega]x``) with the stretch schedule of the model as documented (eq. 3 and the plant's
period rule), not with the closed forms the library uses, and resampled every 0.001 mm.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

#: Resampling step of the dense reference, mm: a sampled minimum of a 1-Lipschitz function is at most
#: half of it above the true minimum.
SPACING = 1e-3


def _rhs(_s, y, omega):
    rotation = y[3:].reshape(3, 3)
    hat = np.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
    return np.concatenate([rotation[:, 0], (rotation @ hat).ravel()])


def stretches(theta, length, curvature, model, max_curvature, spin_length):
    """[(length, body angular velocity)] of one command, from the model's description."""
    if model == "ideal" or length == 0.0:
        return [(length, (0.0, 0.0, curvature))]
    duty = max(0.0, 1.0 - curvature / max_curvature)
    if duty == 0.0:
        return [(length, (0.0, 0.0, max_curvature))]
    periods = max(1, math.ceil(length / (spin_length / duty) - 1e-9))
    bend, spin = (1.0 - duty) * length / periods, duty * length / periods
    out = []
    for _ in range(periods):
        if bend > 0.0:
            out.append((bend, (0.0, 0.0, max_curvature)))
        out.append((spin, (2.0 * math.pi / spin, 0.0, max_curvature)))
    return out


def dense_positions(position, quaternion, theta, length, curvature, model="ideal", max_curvature=0.04, spin_length=1.0, spacing=SPACING):
    """Tip positions every ``spacing`` mm (and at the end) of one command, shape (M, 3)."""
    rotation = Rotation.from_quat(quaternion).as_matrix() @ Rotation.from_rotvec([theta, 0.0, 0.0]).as_matrix()
    y = np.concatenate([np.asarray(position, float), rotation.ravel()])
    grid = np.append(np.arange(0.0, length, spacing), length)
    pieces = stretches(theta, length, curvature, model, max_curvature, spin_length)
    ends = np.cumsum([piece for piece, _ in pieces])
    # each grid point belongs to the first stretch that ends at or after it (the last takes the rest)
    owner = np.minimum(np.searchsorted(ends, grid, side="left"), len(pieces) - 1)
    out, start = [], 0.0
    for i, (piece, omega) in enumerate(pieces):
        sol = solve_ivp(_rhs, (0.0, piece), y, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True, args=(np.array(omega),))
        local = np.clip(grid[owner == i] - start, 0.0, piece)
        if local.size:
            out.append(sol.sol(local)[:3].T)
        y = sol.y[:, -1]
        start = ends[i]
    return np.vstack(out)
