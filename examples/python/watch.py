#!/usr/bin/env python3
"""Watch kfml's estimates and fault events over Zenoh: a live table, one row per estimate.

    pip install eclipse-zenoh==1.10.2
    python3 examples/python/watch.py -e tcp/127.0.0.1:7447

Subscribes to <prefix>/<stream>/estimate and <prefix>/<stream>/fault (every stream by
default), prints each estimate as a table row (stream, t, seq, each parameter's estimate and
standard error, the parameters named as faulty) and each fault event as it arrives. Stops on
Ctrl-C, after --count estimates, or after --timeout seconds; --json-summary FILE then writes
what was received per stream (counts, first and last seq, gaps in seq, the last estimate) and
every fault event, for scripts and tests. Exit code 0, or 1 when --count was not reached
before --timeout, 2 on bad usage.
"""

import argparse
import json
import math
import signal
import sys
import threading
import time

import zenoh


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (peer mode; default: none)")
    p.add_argument("-m", "--mode", choices=["peer", "client"], default="peer",
                   help="Zenoh session mode (default peer)")
    p.add_argument("--no-multicast-scouting", action="store_true",
                   help="disable multicast scouting (find the daemon through -e only)")
    p.add_argument("--prefix", default="kfml", help="key prefix of the daemon (default kfml)")
    p.add_argument("--stream", default="*",
                   help="stream id to watch (default *: every stream)")
    p.add_argument("--count", type=int, default=None, metavar="N",
                   help="stop after N estimates (all streams together)")
    p.add_argument("--timeout", type=float, default=None, metavar="SECS",
                   help="stop after SECS seconds")
    p.add_argument("--every", type=int, default=1, metavar="K",
                   help="print every K-th estimate of a stream (fault events always)")
    p.add_argument("--json-summary", default=None, metavar="FILE",
                   help="write a JSON summary of what was received at the end ('-' = stdout)")
    p.add_argument("-q", "--quiet", action="store_true", help="print no table, only events")
    args = p.parse_args(argv)
    if args.count is not None and args.count < 1:
        p.error("--count must be at least 1")
    if args.timeout is not None and not (args.timeout > 0 and math.isfinite(args.timeout)):
        p.error("--timeout must be a positive number of seconds")
    if args.every < 1:
        p.error("--every must be at least 1")
    if "/" in args.stream or not args.stream:
        p.error("--stream must be one key chunk")
    return args


def zenoh_config(args):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.mode == "peer":
        # A peer listens on every interface by default; only where asked.
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


class Watch:
    """What was received, per stream; callbacks run on Zenoh's threads, hence the lock."""

    def __init__(self, args):
        self.args = args
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.streams = {}
        self.faults = []
        self.total = 0
        self.bad = 0
        self.header_for = None

    def _row(self, e):
        names = list(e["parameters"])
        if self.header_for != names:
            self.header_for = names
            cols = "".join(f" {n:>12} {'± std':>10}" for n in names)
            print(f"{'stream':<12} {'t':>8} {'seq':>6}{cols}  fault", flush=True)
        cells = ""
        for n in names:
            std = e["std"].get(n)
            cells += f" {e['parameters'][n]:>12.5g} {('—' if std is None else f'{std:.3g}'):>10}"
        named = ",".join(e["fault"]["parameters"]) or "-"
        print(f"{e['stream']:<12} {e['t']:>8.2f} {e['seq']:>6}{cells}  {named}", flush=True)

    def on_estimate(self, sample):
        try:
            e = json.loads(sample.payload.to_string())
            stream, seq = e["stream"], int(e["seq"])
        except (ValueError, KeyError, TypeError):
            with self.lock:
                self.bad += 1
            return
        with self.lock:
            s = self.streams.setdefault(stream, {
                "estimates": 0, "first_seq": seq, "last_seq": None, "gaps": [],
                "out_of_order": 0, "faults": 0, "last": None})
            if s["last_seq"] is not None:
                if seq == s["last_seq"] + 1:
                    pass
                elif seq > s["last_seq"] + 1:
                    s["gaps"].append([s["last_seq"] + 1, seq - 1])
                else:
                    s["out_of_order"] += 1
            s["last_seq"] = seq if s["last_seq"] is None else max(seq, s["last_seq"])
            s["estimates"] += 1
            s["last"] = {"t": e["t"], "parameters": e["parameters"], "std": e["std"],
                         "fault": e["fault"]}
            self.total += 1
            if not self.args.quiet and s["estimates"] % self.args.every == 1 % self.args.every:
                self._row(e)
            if self.args.count is not None and self.total >= self.args.count:
                self.done.set()

    def on_fault(self, sample):
        try:
            f = json.loads(sample.payload.to_string())
            stream = f["stream"]
        except (ValueError, KeyError, TypeError):
            with self.lock:
                self.bad += 1
            return
        with self.lock:
            self.faults.append(f)
            if stream in self.streams:
                self.streams[stream]["faults"] += 1
            state = "active" if f.get("active") else "cleared"
            devs = ", ".join(f"{n} = {d['estimate']:.4g} (nominal {d['nominal']:.4g}, "
                             f"{100 * d['deviation']:+.0f} %)"
                             for n, d in f.get("parameters", {}).items())
            print(f"FAULT {state}: stream {stream} at t = {f['t']:.2f} s {devs}", flush=True)

    def summary(self, reached):
        with self.lock:
            streams = {}
            for name, s in sorted(self.streams.items()):
                s = dict(s)
                s["contiguous"] = not s["gaps"] and s["out_of_order"] == 0
                streams[name] = s
            return {"estimates": self.total, "count_reached": reached, "bad_payloads": self.bad,
                    "streams": streams, "faults": list(self.faults)}


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    watch = Watch(args)
    signal.signal(signal.SIGINT, lambda *_: watch.done.set())
    signal.signal(signal.SIGTERM, lambda *_: watch.done.set())
    base = f"{args.prefix}/{args.stream}"
    with zenoh.open(zenoh_config(args)) as session:
        est_sub = session.declare_subscriber(f"{base}/estimate", watch.on_estimate)
        flt_sub = session.declare_subscriber(f"{base}/fault", watch.on_fault)
        # A query to the daemon after the declarations: once it is answered (its status
        # queryable replies, with an error for this stream it does not know) the daemon has seen
        # the subscriptions, so nothing it publishes from now on is missed. Asked again until a
        # reply comes: a peer whose link is not up yet gets none (up to 30 s, then goes on).
        ready_by = time.monotonic() + 30.0
        while time.monotonic() < ready_by:
            if list(session.get(f"{args.prefix}/watch-py-ready/status", timeout=2.0)):
                break
            time.sleep(0.1)
        print(f"watching {base}/estimate and {base}/fault", file=sys.stderr, flush=True)
        deadline = None if args.timeout is None else time.monotonic() + args.timeout
        while not watch.done.is_set():
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            watch.done.wait(0.2 if left is None else min(0.2, left))
        est_sub.undeclare()
        flt_sub.undeclare()
    reached = args.count is not None and watch.total >= args.count
    summary = watch.summary(reached)
    if args.json_summary == "-":
        print(json.dumps(summary), flush=True)
    elif args.json_summary:
        with open(args.json_summary, "w", encoding="utf-8") as f:
            json.dump(summary, f, indent=1)
    print(f"received {watch.total} estimates from {len(summary['streams'])} stream(s), "
          f"{len(summary['faults'])} fault events", file=sys.stderr, flush=True)
    return 1 if (args.count is not None and not reached) else 0


if __name__ == "__main__":
    sys.exit(main())
