#!/usr/bin/env python3
"""Largest differences between two `kfml fit` outputs of the same data (JSON lines).

    scripts/compare-fits.py OLD.jsonl NEW.jsonl

Prints, over the windows both fitted: the largest |Δp̂| in units of the old std and relative, the
largest relative change of each std, the largest change of a smoothed state, the filter passes
(fit.evaluations) of each, and the windows whose fault decision differs.
"""
import json
import sys


def load(path):
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f]


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    old, new = load(sys.argv[1]), load(sys.argv[2])
    if len(old) != len(new):
        sys.exit(f"{len(old)} estimates vs {len(new)}: not the same run")
    dp_std, dp_rel, dstd, passes, decisions, smoothed = {}, {}, {}, [0, 0], 0, 0.0
    for a, b in zip(old, new):
        if not a.get("fit") or not b.get("fit"):
            continue
        passes[0] += a["fit"]["evaluations"]
        passes[1] += b["fit"]["evaluations"]
        for name, p in a["parameters"].items():
            q, s, t = b["parameters"][name], a["std"][name], b["std"][name]
            dp_rel[name] = max(dp_rel.get(name, 0.0), abs(q - p) / abs(p))
            if s and t:
                dp_std[name] = max(dp_std.get(name, 0.0), abs(q - p) / s)
                dstd[name] = max(dstd.get(name, 0.0), abs(t - s) / s)
        fa, fb = a["fault"], b["fault"]
        decisions += (fa["active"], fa["parameters"]) != (fb["active"], fb["parameters"])
        if a.get("smoothed") and b.get("smoothed"):
            for xa, xb in zip(a["smoothed"]["x"], b["smoothed"]["x"]):
                smoothed = max(smoothed, max(abs(u - v) for u, v in zip(xa, xb)))
    fmt = lambda d: ", ".join(f"{k} {v:.3g}" for k, v in d.items())
    print(f"max |dp|/std: {fmt(dp_std)}")
    print(f"max |dp|/|p|: {fmt(dp_rel)}")
    print(f"max |dstd|/std: {fmt(dstd)}")
    print(f"max |d smoothed x|: {smoothed:.3g}")
    print(f"filter passes of the fits: {passes[0]} -> {passes[1]}")
    print(f"windows whose fault decision differs: {decisions}")


if __name__ == "__main__":
    main()
