"""The machine's own timing noise: the same fixed computation, started every period, timed.

A loop whose work never changes still sees its compute time spread on a shared or virtual
machine (caches, other tenants, interrupts, frequency). This measures that spread with a fixed
number of 64×64 matrix products, calibrated once to about --work-us, started on absolute 1 kHz
deadlines (busy-wait, no sleep) for --cycles cycles. The p99/p50 ratio is the floor any loop's
p99 sits on here: a supervisor cycle of p50 X cannot show p99 below about ratio × X.

    python benchmarks/bench_machine_jitter.py                      # ~600 µs of work, 10 000 cycles
    python benchmarks/bench_machine_jitter.py --work-us 300 --fifo 50   # SCHED_FIFO (Linux, needs
                                                                   # CAP_SYS_NICE or root)

The last line printed is one JSON object; keys: work_p50_us, work_p90_us, work_p99_us,
work_max_us, p99_over_p50, products, cycles, fifo_priority, cpu_count.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work-us", type=float, default=600.0, help="target work per cycle")
    parser.add_argument("--cycles", type=int, default=10_000)
    parser.add_argument("--period-us", type=float, default=1000.0)
    parser.add_argument("--fifo", type=int, default=None, metavar="PRIORITY",
                        help="run under SCHED_FIFO at this priority")
    args = parser.parse_args(argv)
    if args.fifo is not None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
    rng = np.random.default_rng(0)
    a, b = rng.random((64, 64)), rng.random((64, 64))
    out = np.empty((64, 64))

    def work(n: int) -> None:
        for _ in range(n):
            np.matmul(a, b, out=out)

    # calibrate: the median of 50 timed runs of n products, n scaled to the target
    n = 16
    for _ in range(3):
        times = []
        for _ in range(50):
            t = time.perf_counter()
            work(n)
            times.append(time.perf_counter() - t)
        n = max(1, round(n * args.work_us * 1e-6 / float(np.median(times))))
    period = args.period_us * 1e-6
    spent = np.empty(args.cycles)
    t0 = time.perf_counter() + 0.01
    for k in range(args.cycles):
        deadline = t0 + k * period
        while time.perf_counter() < deadline:
            pass
        start = time.perf_counter()
        work(n)
        spent[k] = time.perf_counter() - start
    us = spent * 1e6
    p50, p90, p99 = (float(np.percentile(us, q)) for q in (50, 90, 99))
    print(json.dumps({
        "work_p50_us": round(p50, 1),
        "work_p90_us": round(p90, 1),
        "work_p99_us": round(p99, 1),
        "work_max_us": round(float(us.max()), 1),
        "p99_over_p50": round(p99 / p50, 2),
        "products": n,
        "cycles": args.cycles,
        "fifo_priority": args.fifo,
        "cpu_count": os.cpu_count(),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
