"""What the test suite compiles: a report of ``CONTACTJAX_COMPILE_LOG`` (tests/conftest.py).

    CONTACTJAX_COMPILE_LOG=/tmp/clog python -m pytest -n 2 --dist loadgroup
    python scripts/compile_report.py /tmp/clog [--top 25]

Prints three tables: seconds of tracing, lowering and XLA compilation per test; per program name
(how many compilations, how many persistent-cache hits cannot be attributed to a name, so they are
counted per test); and the programs compiled more than once (each repeat is a lever: the same
program with other static arguments or shapes, or compiled in two processes at once).  Only the
test processes are seen, not the CLI subprocesses the tests start.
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
    a = ap.parse_args()
    files = glob.glob(os.path.join(a.folder, "*.jsonl"))
    if not files:
        raise SystemExit(f"compile_report: no *.jsonl in {a.folder!r} (run the tests with CONTACTJAX_COMPILE_LOG)")
    rows = [json.loads(line) for f in files for line in open(f) if line.strip()]
    per_test = collections.defaultdict(lambda: collections.Counter())
    per_fun = collections.defaultdict(lambda: collections.Counter())
    for r in rows:
        t = per_test[r["test"] or "(collection / fixtures)"]
        t[r["stage"]] += r["s"]
        if r["stage"] == "xla":
            t["n"] += 1
            f = per_fun[r["fun"]]
            f["n"] += 1
            f["xla"] += r["s"]
        elif r["stage"] == "cache_hit":
            t["hits"] += 1
        elif r["stage"] == "trace" and r["fun"]:
            per_fun[r["fun"]]["trace"] += r["s"]
    tot = collections.Counter()
    for c in per_test.values():
        tot.update(c)
    print(f"# {len(files)} processes; trace {tot['trace']:.0f} s, lower {tot['lower']:.0f} s, XLA {tot['xla']:.0f} s, "
          f"{int(tot['n'])} XLA compilations (of which {int(tot['hits'])} persistent-cache hits)\n")
    print("| test | trace s | lower s | XLA s | compilations | cache hits |\n|---|---:|---:|---:|---:|---:|")
    key = lambda kv: -(kv[1]["trace"] + kv[1]["lower"] + kv[1]["xla"])  # noqa: E731
    for name, c in sorted(per_test.items(), key=key)[: a.top]:
        print(f"| {name} | {c['trace']:.1f} | {c['lower']:.1f} | {c['xla']:.1f} | {int(c['n'])} | {int(c['hits'])} |")
    print("\n| program | compilations | XLA s | trace s |\n|---|---:|---:|---:|")
    for name, c in sorted(per_fun.items(), key=lambda kv: -kv[1]["xla"])[: a.top]:
        print(f"| {name} | {int(c['n'])} | {c['xla']:.1f} | {c['trace']:.1f} |")


if __name__ == "__main__":
    main()
