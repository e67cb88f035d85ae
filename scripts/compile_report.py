"""What the test suite compiles: a report of ``CONTACTJAX_COMPILE_LOG`` (tests/conftest.py).

    CONTACTJAX_COMPILE_LOG=/tmp/clog python -m pytest -n 2 --dist loadgroup
    python scripts/compile_report.py /tmp/clog [--top 25] [--small 0.2]

Prints a summary line (tracing, lowering and XLA seconds; how many XLA compilations, how many
were persistent-cache hits, and how much went to compilations under ``--small`` seconds: single
operations of eager calls, a lever of its own), then two tables: seconds per test, and XLA
compilations per program name (jit(<lambda>) lumps every jitted lambda together).  Tracing
events carry no program name, so tracing is reported per test only.  Only the test processes
are seen, not the CLI subprocesses the tests start.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--small", type=float, default=0.2, help="XLA seconds below which a compilation counts as small")
    a = ap.parse_args()
    files = glob.glob(os.path.join(a.folder, "*.jsonl"))
    if not files:
        raise SystemExit(f"compile_report: no *.jsonl in {a.folder!r} (run the tests with CONTACTJAX_COMPILE_LOG)")
    rows = [json.loads(line) for f in files for line in open(f) if line.strip()]
    per_test = collections.defaultdict(collections.Counter)
    per_fun = collections.defaultdict(collections.Counter)
    small = collections.Counter()
    for r in rows:
        t = per_test[r["test"] or "(collection, fixtures)"]
        t[r["stage"]] += r["s"]
        if r["stage"] == "xla":
            t["n"] += 1
            per_fun[r["fun"]]["n"] += 1
            per_fun[r["fun"]]["xla"] += r["s"]
            if r["s"] < a.small:
                small["n"] += 1
                small["xla"] += r["s"]
        elif r["stage"] == "cache_hit":
            t["hits"] += 1
    tot = collections.Counter()
    for c in per_test.values():
        tot.update(c)
    print(
        f"# {len(files)} processes: trace {tot['trace']:.0f} s, lower {tot['lower']:.0f} s, XLA {tot['xla']:.0f} s; "
        f"{int(tot['n'])} XLA compilations, {int(tot['hits'])} of them persistent-cache hits; "
        f"{int(small['n'])} under {a.small:g} s ({small['xla']:.0f} s of XLA)\n"
    )
    print("| test | trace s | lower s | XLA s | compilations | cache hits |\n|---|---:|---:|---:|---:|---:|")
    key = lambda kv: -(kv[1]["trace"] + kv[1]["lower"] + kv[1]["xla"])  # noqa: E731
    for name, c in sorted(per_test.items(), key=key)[: a.top]:
        print(f"| {name} | {c['trace']:.1f} | {c['lower']:.1f} | {c['xla']:.1f} | {int(c['n'])} | {int(c['hits'])} |")
    print("\n| program | compilations | XLA s |\n|---|---:|---:|")
    for name, c in sorted(per_fun.items(), key=lambda kv: -kv[1]["xla"])[: a.top]:
        print(f"| {name} | {int(c['n'])} | {c['xla']:.1f} |")


if __name__ == "__main__":
    main()
