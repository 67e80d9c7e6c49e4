#!/bin/bash
# Compare two release builds of pleura on one capture, alternated in the
# same session (this machine's run-to-run noise is ±20 %, so only numbers
# from one run of this script compare): in-process `bench` (paper and
# default mode) twice each, then 9 whole processes per mode and the paper
# mode's peak RSS.
#   scripts/ab_bench.sh BEFORE_BINARY AFTER_BINARY [CAPTURE]
# e.g. cp target/release/pleura /tmp/pleura-before; (change, rebuild);
#      scripts/ab_bench.sh /tmp/pleura-before target/release/pleura
set -euo pipefail
A=${1:?before binary}; B=${2:?after binary}
F=${3:-../shared/fixtures/atp-vitpose-01}
for round in 1 2; do
  for bin in "$A" "$B"; do
    echo "== $bin, round $round"
    "$bin" bench "$F" --runs 15 --mode paper 2>&1 | grep -E "median|last run|surface|peak"
    "$bin" bench "$F" --runs 30 2>&1 | grep -E "median|peak"
  done
done
for bin in "$A" "$B"; do
  echo "== whole process, $bin (ms, sorted)"
  for m in paper default; do
    ts=()
    for _ in $(seq 9); do
      s=$(date +%s%N); "$bin" localize "$F" --mode "$m" > /dev/null 2>&1 || true; e=$(date +%s%N)
      ts+=($(( (e - s) / 1000000 )))
    done
    echo "$m: $(printf '%s\n' "${ts[@]}" | sort -n | tr '\n' ' ')"
  done
  /usr/bin/time -f "paper mode peak RSS %M KB" "$bin" localize "$F" --mode paper > /dev/null 2> /tmp/ab_bench_time.txt || true
  tail -1 /tmp/ab_bench_time.txt
done
