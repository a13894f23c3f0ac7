"""Env stepping with scipy's quaternion against cfohlr.tasks.fast_quaternion, in one run.

    .venv/bin/python benchmarks/quaternion_ab.py

Steps the 10 ML10 train classes in-process (one env each, random actions, 200 steps) three
times each way, alternating, and prints steps/s and the ratio of the medians. The observations
are the same bits either way (tests/test_fast_quaternion.py).
"""

import importlib
import pkgutil
import time

import metaworld.envs as envs
import numpy as np
from scipy.spatial.transform import Rotation

from cfohlr.tasks import Sampler, load_benchmark_by_name
from cfohlr.tasks import fast_quaternion as fq

MODULES = [m for m in (importlib.import_module(f"metaworld.envs.{i.name}")
                       for i in pkgutil.iter_modules(envs.__path__)) if hasattr(m, "Rotation")]


def set_fast(on: bool) -> None:
    for m in MODULES:
        m.Rotation = fq.FastRotation if on else Rotation


if __name__ == "__main__":
    bench = load_benchmark_by_name("ml10")
    tasks = [next(t for t in bench.train_tasks if t.category == c) for c in bench.train_classes]
    rng = np.random.default_rng(0)
    with Sampler(len(tasks), 0, horizon=200, n_roll=1) as s:
        res = {True: [], False: []}
        for _ in range(3):
            for on in (False, True):
                set_fast(on)
                s.set_tasks(tasks)
                s.reset()
                t0 = time.perf_counter()
                for _step in range(200):
                    s.step(rng.uniform(-1, 1, (len(tasks), 4)).astype(np.float32))
                res[on].append(2000 / (time.perf_counter() - t0))
    for on in (False, True):
        print("fast" if on else "scipy", [round(x) for x in res[on]], "steps/s")
    print("ratio of medians", np.median(res[True]) / np.median(res[False]))
