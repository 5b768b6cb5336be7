#!/usr/bin/env python3
"""False alarms and detection delays of `kfml fit` runs (one estimates file per seed).

    scripts/detection.py --fault-t 10 run-1.jsonl run-2.jsonl ...

Normal windows: fitted estimates with t before the fault and not learning a baseline
(`baseline` != "learning"); an alarm is an active fault on one. The delay of a run is the time
from the fault to the first estimate at or after it with an active fault. Standard library only.
"""
import argparse
import json


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fault-t", type=float, required=True, help="time of the fault, s")
    ap.add_argument("--within", type=float, default=1.0, help="delay target, s (default 1.0)")
    ap.add_argument("files", nargs="+", help="kfml fit outputs, one per seed")
    a = ap.parse_args()
    normal = alarms = misses = 0
    delays = []
    for path in a.files:
        first = None
        with open(path) as f:
            for line in f:
                e = json.loads(line)
                if e.get("fit") is None or e.get("baseline") == "learning":
                    continue
                active = e["fault"]["active"]
                if e["t"] < a.fault_t - 1e-9:
                    normal += 1
                    alarms += active
                elif active and first is None:
                    first = e["t"] - a.fault_t
        if first is None:
            misses += 1
        else:
            delays.append(first)
    delays.sort()
    pct = lambda q: delays[round((len(delays) - 1) * q)] if delays else float("nan")
    within = sum(d <= a.within + 1e-9 for d in delays)
    print(
        f"runs {len(a.files)}: false alarms {alarms}/{normal} normal windows "
        f"({100.0 * alarms / max(normal, 1):.2f} %); delay median {pct(0.5):.2f} s, "
        f"p95 {pct(0.95):.2f} s, max {pct(1.0):.2f} s; detected within {a.within} s in "
        f"{within}/{len(a.files)} runs; misses {misses}"
    )


if __name__ == "__main__":
    main()
