#!/usr/bin/env bash
# The main job: the daemon on config/replay.toml, driven through one full
# cycle (localize -> move T1 -> contact -> hold -> retract) by `pleura ctl`,
# printing each state change; then shut down.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${PLEURA_BIN:-./target/release/pleura}
mkdir -p target/replay
out=target/replay/daemon.out
"$bin" --config config/replay.toml daemon --listen 127.0.0.1:0 --http-listen 127.0.0.1:0 >"$out" 2>target/replay/daemon.log &
pid=$!
trap 'kill "$pid" 2>/dev/null || true' EXIT
for _ in $(seq 100); do
  grep -q "listening on" "$out" 2>/dev/null && break
  kill -0 "$pid" 2>/dev/null || { cat target/replay/daemon.log >&2; exit 1; }
  sleep 0.1
done
addr=$(sed -n 's/^pleura daemon: listening on //p' "$out")
page=$(sed -n 's/^pleura daemon: page on //p' "$out")
echo "replay cycle: daemon on $addr, the operator's page on $page (config/replay.toml, journal target/replay/journal.sqlite3)"
"$bin" ctl --connect "$addr" localize posture=front
"$bin" ctl --connect "$addr" move target=T1 localization_id=last
"$bin" ctl --connect "$addr" shutdown
wait "$pid"
trap - EXIT
echo "replay cycle: done; the session: $bin journal --journal target/replay/journal.sqlite3 list"
