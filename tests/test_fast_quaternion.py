"""The sampler's stand-in for scipy's quaternion gives scipy's bits on every matrix Meta-World
envs produce (and on random rotations); anything else goes to scipy itself."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cfohlr.tasks.fast_quaternion import FastRotation, quat_from_matrix


def test_bit_identical_to_scipy_on_random_and_axis_rotations() -> None:
    mats = [*Rotation.random(3000, random_state=0).as_matrix(), np.eye(3),
            *(Rotation.from_euler(ax, a).as_matrix() for ax in "xyz"
              for a in np.linspace(-np.pi, np.pi, 101))]
    for m in mats:
        np.testing.assert_array_equal(quat_from_matrix(m), Rotation.from_matrix(m).as_quat())


def test_bit_identical_on_the_matrices_of_metaworld_envs() -> None:
    """Every body's world rotation along random-action rollouts of the ML10 train classes (their
    objects turn: doors, drawers, pegs, picked objects)."""
    from cfohlr.tasks import Sampler, load_benchmark_by_name

    bench = load_benchmark_by_name("ml10")
    tasks = [next(t for t in bench.train_tasks if t.category == c) for c in bench.train_classes]
    rng = np.random.default_rng(0)
    checked = 0
    with Sampler(len(tasks), 0, horizon=40, n_roll=1) as s:
        s.set_tasks(tasks)
        s.reset()
        for _ in range(40):
            s.step(rng.uniform(-1, 1, (len(tasks), 4)).astype(np.float32))
            for env in s._block.active:
                for m in env.data.xmat:
                    np.testing.assert_array_equal(quat_from_matrix(m),
                                                  Rotation.from_matrix(m.reshape(3, 3)).as_quat())
                    checked += 1
    assert checked > 5000


def test_other_matrices_go_to_scipy() -> None:
    skew = np.eye(3) + 1e-6 * np.arange(9).reshape(3, 3)   # not orthogonal: scipy projects it
    np.testing.assert_array_equal(FastRotation.from_matrix(skew).as_quat(),
                                  Rotation.from_matrix(skew).as_quat())
    with pytest.raises(ValueError):                        # a reflection: scipy refuses it
        quat_from_matrix(np.diag([1.0, 1.0, -1.0]))
