#!/usr/bin/env bash
# Side by side: the independent Python implementation's sliding run (statsmodels) and `kfml fit`
# on the same data file, alternately, several times; prints the median per-fit time of each and
# the ratio. Not part of CI (it needs the peer and its Python packages).
#
#   scripts/compare-peer.sh PEER_DIR [DATA.csv] [ROUNDS] [CASE]
#   PEER_DIR: the folder with kfml_peer.py and requirements.txt (a venv is made under out/)
#   CASE: a (N = 30, the default) or b (N = 10); both sides use that window and a zero-order hold
set -euo pipefail
peer=${1:?usage: scripts/compare-peer.sh PEER_DIR [DATA.csv] [ROUNDS] [CASE]}
case=${4:-a}
data=${2:-tests/data/case_${case}_seed1.data.csv}
rounds=${3:-3}
case $case in a) window=30 ;; b) window=10 ;; *) echo "CASE must be a or b" >&2; exit 2 ;; esac
cd "$(dirname "$0")/.."
mkdir -p out
venv=out/peer-venv
[ -x "$venv/bin/python" ] || { python3 -m venv "$venv" && "$venv/bin/pip" install -q -r "$peer/requirements.txt"; }
cargo build --release -q
for i in $(seq "$rounds"); do
  "$venv/bin/python" "$peer/kfml_peer.py" run --case "$case" --data "$data" --backend statsmodels --no-smooth \
      --out out/peer-run.csv > /dev/null
  peer_ms=$(python3 -c "import csv,statistics;r=[float(x['fit_cpu_seconds']) for x in csv.DictReader(open('out/peer-run.csv')) if int(x['fault'])>=0];print(statistics.median(r)*1e3)")
  for prior in running refilter; do
    target/release/kfml fit --model config/models/robot-joint.json -N "$window" --prior "$prior" "$data" > out/kfml-run.jsonl
    kfml_ms=$(python3 -c "import json,statistics;f=[json.loads(l)['fit'] for l in open('out/kfml-run.jsonl')];print(statistics.median([x['micros'] for x in f if x])/1e3)")
    python3 -c "print(f'case $case N = $window round $i: peer (statsmodels) {float($peer_ms):.3f} ms/fit, kfml ($prior) {float($kfml_ms):.3f} ms/fit, ratio {float($peer_ms)/float($kfml_ms):.0f}x')"
  done
done
