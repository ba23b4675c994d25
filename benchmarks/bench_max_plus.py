"""Max-plus speed and solution quality: c3f vs a port of the DCG reference implementation.

For each (B, n, A) on a full coordination graph with N(0, 1) utilities and payoffs, prints the time
per call and joint actions per second of

* ``reference``: :func:`c3f.testing.reference_max_plus`, a straightforward port of the reference
  (8 synchronous iterations, float64, anytime re-scoring each iteration), measured in the same run;
* ``c3f``: :func:`c3f.modules.max_plus` (eager);
* ``c3f compiled``: ``max_plus(..., compile=True)`` (skipped with ``--no-compile``; compile time is
  reported separately and not part of the per-call time),

how often c3f's joint action equals the reference's (and how often their joint values agree: loopy
max-plus can tie exactly between two joint actions, which float rounding then breaks either way),
and the optimality rate of both against brute force.

Run:
    python benchmarks/bench_max_plus.py [--threads 2] [--no-compile] [--quality-instances 1000]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from common import machine_description

from c3f.modules import CoordinationGraph, brute_force_argmax, joint_q, max_plus
from c3f.testing import reference_max_plus

SIZES = [(1, 5, 5), (1, 8, 5), (3200, 5, 5), (3200, 8, 5), (3840, 5, 11)]


def seconds_per_call(fn, min_time: float = 0.5, repeats: int = 5) -> float:
    """Median over ``repeats`` rounds of the mean time per call, each round lasting >= ``min_time``."""
    fn()
    start, calls = time.perf_counter(), 0
    while time.perf_counter() - start < min_time / 5:
        fn()
        calls += 1
    per_round = max(1, int(calls * 5 * min_time / max(time.perf_counter() - start, 1e-9) / 5))
    rounds = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(per_round):
            fn()
        rounds.append((time.perf_counter() - start) / per_round)
    return statistics.median(rounds)


def instances(b: int, n: int, a: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, CoordinationGraph]:
    graph = CoordinationGraph.full(n)
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(b, n, a, generator=g)
    p = torch.randn(b, graph.n_edges, a, a, generator=g)
    return u, p, graph


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--quality-instances", type=int, default=1000)
    parser.add_argument("--min-time", type=float, default=0.5, help="seconds per timing round")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    print(machine_description())
    print("full graph, N(0, 1) factors, 8 iterations, anytime\n")
    header = "| B | n | A | variant | µs / call | joint actions / s | speed-up | same action | same value |"
    print(header)
    print("|---" * (header.count("|") - 1) + "|")
    compile_times = {}
    for b, n, a in SIZES:
        u, p, graph = instances(b, n, a, seed=b * 100 + n * 10 + a)
        ef, et = graph.edges_from, graph.edges_to
        ref_actions = reference_max_plus(u, p, ef, et)
        ref_values = joint_q(u.double(), p.double(), graph, ref_actions)
        t_ref = seconds_per_call(
            lambda u=u, p=p, ef=ef, et=et: reference_max_plus(u, p, ef, et), args.min_time
        )
        rows = [("reference port", t_ref, ref_actions)]
        rows.append(
            ("c3f", seconds_per_call(lambda u=u, p=p, g=graph: max_plus(u, p, g), args.min_time), None)
        )
        if not args.no_compile:
            start = time.perf_counter()
            max_plus(u, p, graph, compile=True)
            compile_times[(b, n, a)] = time.perf_counter() - start
            t = seconds_per_call(lambda u=u, p=p, g=graph: max_plus(u, p, g, compile=True), args.min_time)
            rows.append(("c3f compiled", t, None))
        for name, t, actions in rows:
            if actions is None:
                actions = max_plus(u, p, graph, compile=name.endswith("compiled"))
            same_action = (actions == ref_actions).all(-1).float().mean().item()
            values = joint_q(u.double(), p.double(), graph, actions)
            same_value = ((values - ref_values).abs() < 1e-6).float().mean().item()
            print(
                f"| {b} | {n} | {a} | {name} | {t * 1e6:,.0f} | {b / t:,.0f} | {t_ref / t:.1f}x "
                f"| {same_action:.2%} | {same_value:.2%} |"
            )
    if compile_times:
        print(
            "\nfirst compiled call (compilation) per size, s: "
            + ", ".join(f"{k}: {v:.1f}" for k, v in compile_times.items())
        )

    # Solution quality against brute force (n = 5, A = 5, full graph).
    u, p, graph = instances(args.quality_instances, 5, 5, seed=12345)
    best = joint_q(u.double(), p.double(), graph, brute_force_argmax(u, p, graph))
    print(f"\nsolution quality on {args.quality_instances} full-graph instances, n = 5, A = 5:")
    print("| variant | optimal | mean gap to optimum |")
    print("|---|---|---|")
    for name, actions in [
        ("reference port", reference_max_plus(u, p, graph.edges_from, graph.edges_to)),
        ("c3f", max_plus(u, p, graph)),
    ]:
        gap = best - joint_q(u.double(), p.double(), graph, actions)
        print(f"| {name} | {(gap < 1e-6).float().mean().item():.1%} | {gap.mean().item():.4f} |")


if __name__ == "__main__":
    main()
