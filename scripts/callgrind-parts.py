#!/usr/bin/env python3
"""Instructions of a `kfml fit` run, whole and per part of the estimator's step (callgrind).

    scripts/callgrind-parts.py [--bin target/release/kfml] [-- FIT ARGS...]

Without FIT ARGS: case a with the default settings (N = 30, refilter prior, lrt),
`fit --model config/models/robot-joint.json --window 30 --prior refilter --detect lrt
tests/data/case_a_seed1.data.csv`. Needs valgrind (callgrind, callgrind_annotate) and a release
build (`cargo build --release`). Instruction counts do not depend on the machine's speed, so this
is the measure of work that noisy timings are not. The parts are the inclusive instructions of
functions kept out of line for this purpose (see the `#[inline(never)]` notes in the core); a
part's callees are in it (the smoother and the adequacy tests are inside the window pass and are
also shown on their own; the window pass's own filter pass is its total less those two).
"""
import argparse
import json
import os
import re
import subprocess
import sys
import tempfile

DEFAULT = [
    "fit", "--model", "config/models/robot-joint.json", "--window", "30",
    "--prior", "refilter", "--detect", "lrt", "tests/data/case_a_seed1.data.csv",
]

# (label, function name as callgrind names it)
PARTS = [
    ("the whole step (Estimator::step)", "kfml_core::estimator::Estimator::step"),
    ("  fit (fit_window: BFGS, Hessian, Newton finish)", "kfml_core::fit::fit_window"),
    ("  window pass at p̂ (with adequacy and smoother)", "kfml_core::estimator::Estimator::window_pass"),
    ("    adequacy tests (NIS, Ljung–Box)", "kfml_core::adequacy::Adequacy::assess"),
    ("    smoother (RTS means)", "kfml_core::smoother::rts_means"),
    ("  NLL at nominal (the LRT)", "kfml_core::estimator::Estimator::nll_at"),
    ("  decision (Detector::observe)", "kfml_core::detect::Detector::observe"),
    ("  change-point search (Estimator::isolate)", "kfml_core::estimator::Estimator::isolate"),
    ("  running filter", "kfml_core::estimator::Estimator::advance_running_filter"),
    ("JSON lines (sink::line)", "kfml_core::sink::line"),
]
PASS = "kfml_core::pass::run"


def calls_of(out_file, name):
    """Calls of function `name` in a callgrind output file (its compressed name table)."""
    names, cfn, total = {}, None, 0
    with open(out_file, encoding="utf-8", errors="replace") as f:
        for line in f:
            m = re.match(r"(c?fn)=\((\d+)\)(?: (.*))?", line)
            if m:
                kind, ident, text = m.groups()
                if text:
                    names[ident] = text.strip()
                if kind == "cfn":
                    cfn = names.get(ident)
                continue
            if line.startswith("calls=") and cfn == name:
                total += int(line.split("=", 1)[1].split()[0])
    return total


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", default="target/release/kfml")
    ap.add_argument("args", nargs="*", help="kfml arguments (default: case a, default settings)")
    a = ap.parse_args()
    args = a.args or DEFAULT
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "callgrind.out")
        run = subprocess.run(
            ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", a.bin, *args],
            capture_output=True, text=True,
        )
        if run.returncode != 0:
            sys.exit(f"valgrind {a.bin} {' '.join(args)} failed:\n{run.stderr[-2000:]}")
        total = int(re.search(r"Collected : (\d+)", run.stderr).group(1))
        estimates = [json.loads(l) for l in run.stdout.splitlines() if l.startswith("{")]
        estimates = [e for e in estimates if "seq" in e]
        fits = [e["fit"] for e in estimates if e.get("fit") and not e["fit"].get("skipped")]
        ann = subprocess.run(
            ["callgrind_annotate", "--inclusive=yes", "--threshold=100", out],
            capture_output=True, text=True, check=True,
        ).stdout
        # A function's inclusive count is listed once per source file its inlined code came
        # from; the largest is the function's own total.
        inclusive = {}
        for line in ann.splitlines():
            m = re.match(r"\s*([\d,]+) \([^)]*\)\s+\S*?:(\S.*?)(?: \[.*\])?$", line)
            if m:
                ir = int(m.group(1).replace(",", ""))
                fn = m.group(2)
                inclusive[fn] = max(inclusive.get(fn, 0), ir)
        passes = calls_of(out, PASS)
    n = max(len(estimates), 1)
    print(f"kfml {' '.join(args)}")
    print(f"{len(estimates)} estimates, {len(fits)} fits; {total / 1e6:.1f} × 10⁶ instructions in all, "
          f"{total / n / 1e3:.0f} × 10³ per sample")
    evals = sum(f.get("evaluations", 0) for f in fits)
    print(f"filter passes (pass::run calls): {passes} in all, {passes / n:.1f} per sample; "
          f"the fits' own cost/gradient evaluations {evals / max(len(fits), 1):.1f} per fit")
    print()
    print("| part | instructions × 10⁶ | per sample × 10³ | share |")
    print("|---|---|---|---|")
    for label, fn in PARTS:
        ir = inclusive.get(fn)
        if ir is None:
            print(f"| {label} | (not found: {fn}) | | |")
            continue
        print(f"| {label} | {ir / 1e6:.1f} | {ir / n / 1e3:.0f} | {100 * ir / total:.1f} % |")


if __name__ == "__main__":
    main()
