"""A faster stand-in, bit-identical, for scipy's `Rotation.from_matrix(m).as_quat()` in Meta-World.

Every Meta-World v3 env builds its observation with `Rotation.from_matrix(xmat).as_quat()` for
its objects, once per step; scipy's general-purpose path (array-API dispatch, validation, a
Rotation object) costs more than MuJoCo's physics step (docs/benchmarks.md). For the proper
orthogonal matrices MuJoCo produces, scipy computes the quaternion with Shepperd's method on the
largest of (m00, m11, m22, trace) and divides by its norm; `quat_from_matrix` does the same
arithmetic in the same order on Python floats, so it returns the same bits (tested against scipy),
and hands any matrix that scipy would treat otherwise (not orthogonal to its tolerance, or not a
rotation) to scipy itself. `install()` puts it in place of `Rotation` in Meta-World's env modules.
"""

from __future__ import annotations

import importlib
import math
import pkgutil

import numpy as np


def quat_from_matrix(matrix: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion of a rotation matrix (3, 3) (or its 9 values), scalar last, as
    scipy's Rotation.from_matrix(matrix).as_quat() returns it."""
    m = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
    if not _orthogonal_rotation(m):
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(m).as_quat()
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    diag = (a, e, i)
    trace = a + e + i
    decision = (a, e, i, trace)
    choice = decision.index(max(decision))  # the first maximum, as argmax
    rows = ((a, b, c), (d, e, f), (g, h, i))
    q = [0.0, 0.0, 0.0, 0.0]
    if choice != 3:
        p = choice
        j, k = (p + 1) % 3, (p + 2) % 3
        q[p] = 1 - trace + 2 * diag[p]
        q[j] = rows[j][p] + rows[p][j]
        q[k] = rows[k][p] + rows[p][k]
        q[3] = rows[k][j] - rows[j][k]
    else:
        q[0] = h - f
        q[1] = c - g
        q[2] = d - b
        q[3] = 1 + trace
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array(q) / norm


def _orthogonal_rotation(m: np.ndarray) -> bool:
    """What scipy's fast path needs: det > 0 and m m^T close to I (scipy's isclose, atol 1e-12)."""
    gram = m @ m.T
    eye = np.eye(3)
    return bool(np.linalg.det(m) > 0
                and np.all(np.abs(gram - eye) <= 1e-12 + 1e-5 * np.abs(eye)))


class _Quaternion:
    __slots__ = ("_q",)

    def __init__(self, q: np.ndarray) -> None:
        self._q = q

    def as_quat(self) -> np.ndarray:
        return self._q


class FastRotation:
    """The one piece of scipy's Rotation that Meta-World's envs use."""

    @staticmethod
    def from_matrix(matrix: np.ndarray) -> _Quaternion:
        return _Quaternion(quat_from_matrix(matrix))


_installed = False


def install() -> None:
    """Replace `Rotation` by FastRotation in every Meta-World env module that imports it (once
    per process; the sampler's env blocks call it)."""
    global _installed
    if _installed:
        return
    import metaworld.envs as envs

    for info in pkgutil.iter_modules(envs.__path__):
        module = importlib.import_module(f"metaworld.envs.{info.name}")
        if hasattr(module, "Rotation"):
            module.Rotation = FastRotation
    _installed = True
