"""Nanoseconds per call of each torque distribution strategy inside a compiled loop.

Usage: python benchmarks/bench_distribution.py [--poses 200] [--reps 2000]

n = 4, poses of the nominal workspace, random plate forces (about the force
polytope's size, so saturation_aware takes each of its branches).  Prints
each strategy's time and its ratio to pinv, measured in the same run.
"""

import argparse

from par4.analysis.study import strategy_cost


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=200)
    ap.add_argument("--reps", type=int, default=2000)
    a = ap.parse_args()
    cost = strategy_cost(a.poses, a.reps)
    print(f"{'strategy':<17} {'ns/call':>8} {'vs pinv':>8}")
    for k, v in cost.items():
        print(f"{k:<17} {v:>8.0f} {v / cost['pinv']:>7.2f}x")


if __name__ == "__main__":
    main()
