#!/usr/bin/env bash
# Whole commands, cold (empty compilation cache) then warm (the same command again), timed from
# the shell: Python and JAX start, scene load, compile, run and writing files all count.
#   bash benchmarks/commands.sh [sweep] [montecarlo[-xla|-pallas]] [tune] [tune-cpu]   (default: sweep montecarlo tune)
# Prints one JSON line per run; set CACHE to choose the cache folder (emptied first).
set -u
CACHE=${CACHE:-$(mktemp -d)/coopctl-cache}
rm -rf "$CACHE"; mkdir -p "$CACHE"
export XDG_CACHE_HOME=$CACHE
OUT=${OUT_DIR:-$(mktemp -d)}
mkdir -p "$OUT"
py=${PYTHON:-python3}
run() {  # name, then the coopctl arguments
  local name=$1; shift
  for phase in cold warm; do
    rm -rf "$OUT/$name"
    local t0=$EPOCHREALTIME
    $py -m coopctl "$@" --out "$OUT/$name" > "$OUT/$name.$phase.log" 2>&1
    local rc=$? t1=$EPOCHREALTIME
    printf '{"command": "coopctl %s", "phase": "%s", "rc": %d, "seconds": %.2f}\n' "$*" "$phase" "$rc" "$(awk "BEGIN {print $t1 - $t0}")"
    [ $rc -eq 0 ] || tail -20 "$OUT/$name.$phase.log"
  done
}
todo=${*:-sweep montecarlo tune}
for t in $todo; do
  case $t in
    sweep) run sweep sweep peel_off --random 65536 --seeds 1 --duration 200 ;;
    montecarlo) run montecarlo montecarlo --study tuning/peel_off_robustness.toml ;;
    montecarlo-xla) run montecarlo-xla montecarlo --study tuning/peel_off_robustness.toml --impl xla ;;
    montecarlo-pallas) run montecarlo-pallas montecarlo --study tuning/peel_off_robustness.toml --impl pallas ;;
    tune) run tune tune peel_off --duration 20 --seeds 16 --steps 6 --eval-seeds 16 ;;
    tune-cpu) run tune-cpu tune peel_off --duration 20 --seeds 16 --steps 3 --eval-seeds 16 ;;
  esac
done
grep -h "driver:\|steps/s\|wrote\|in [0-9.]* s" "$OUT"/*.warm.log 2>/dev/null | head -20
