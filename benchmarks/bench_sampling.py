"""Drawing the paper's instances: the infeasibility proof with the quick reachable-path test
first (today's sampler) against the proof by hulls alone (the baseline), in one process.

``ReachViaTransit`` (``reject_infeasible``) redraws an instance whose collision it proves
unavoidable; every train, refine and ablation stage draws its N_train instances. One JSON
line per size: the seconds of each, their ratio as ``speedup``, and whether both drew the
same instances (they must: the quick test only skips hulls that cannot prove anything).

Run: ``python benchmarks/bench_sampling.py [--sizes 4000 48000]``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

import numpy as np

from stlsynth.scenarios import ReachViaTransit


@dataclass(frozen=True)
class HullsOnly(ReachViaTransit):
    """The paper's sampler with the proof by hulls alone (the baseline)."""

    def unavoidable_collision(self, x0, params, steps=8):
        x0, params = np.asarray(x0, float), np.asarray(params, float)
        found = np.zeros(len(x0), dtype=int)
        for i in range(len(x0)):
            for k, points in enumerate(self.system.position_hulls(x0[i], min(steps, self.horizon))):
                dist = np.linalg.norm(points[None, :, :] - params[i, :, None, :2], axis=-1)
                if (dist.max(1) < params[i, :, 2]).any():
                    found[i] = k + 1
                    break
        return found


def one(n: int) -> dict:
    """Both samplers on instances 0 .. n - 1 of the train draws of seed 0."""
    timed = {}
    for name, scenario in (("baseline", HullsOnly()), ("candidate", ReachViaTransit())):
        t0 = time.perf_counter()
        timed[name] = (scenario.instances(0, "train", range(n)), time.perf_counter() - t0)
    (base, base_s), (cand, cand_s) = timed["baseline"], timed["candidate"]
    return {
        "bench": "instance_draws",
        "n": n,
        "baseline": "proof by hulls alone",
        "candidate": "reachable path first, then hulls",
        "baseline_s": round(base_s, 2),
        "candidate_s": round(cand_s, 2),
        "speedup": round(base_s / cand_s, 2),
        "same_instances": bool(
            np.array_equal(base.x0, cand.x0) and np.array_equal(base.params, cand.params)
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4000])
    for n in parser.parse_args().sizes:
        print(json.dumps(one(n)), flush=True)


if __name__ == "__main__":
    main()
