#!/usr/bin/env bash
# The autotuner's choices carried from one lent-GPU call to the next. Each machine starts bare, and tuning the
# fused attention's kernels cold took 14-18 s per PV key (20 configs compiled and timed), most of some calls'
# steps. With TRITON_CACHE_AUTOTUNING=1 (device_run.sh sets it) Triton writes one <hash>/<kernel>.autotune.json
# per tuning key into its cache; the hash covers Triton's version, the target, the kernel's source, its configs
# and the key's values, so a restored choice is only ever used for the same code, configs and shapes (anything
# changed is tuned again). The chosen config itself is still compiled (seconds, not one compile per config).
#   device: bash bench/tuning_cache.sh restore GPU      # bench/tuning/GPU.tgz (committed) into the cache
#   device: bash bench/tuning_cache.sh save GPU DIR     # every *.autotune.json of the cache into DIR/GPU.tgz
#   here:   bash bench/tuning_cache.sh keep RESULTS     # RESULTS/_autotune/*.tgz (from a call's results.tgz) to
#                                                       #   bench/tuning/: commit it, and every later call starts
#                                                       #   with those choices
# GPU is the card's name as a file name (device_run.sh: nvidia-smi's, non-alphanumerics as _), so choices made on
# one card model come back on that model only (an H200 call does not run on an H100's picks). FRESH_TUNING=1: restore
# does nothing (a call that must tune afresh, e.g. to compare configs). The packs are a few KB (JSON only) and live
# in git, so that they travel with every checkout (an ignored folder would not reach a fresh one).
set -u
CACHE=${TRITON_CACHE_DIR:-$HOME/.triton/cache}
case "${1:-}" in
  restore)
    f=bench/tuning/${2:?GPU name}.tgz
    if [ -n "${FRESH_TUNING:-}" ]; then echo "== autotune choices: not restored (FRESH_TUNING)"
    elif [ -f "$f" ]; then
      mkdir -p "$CACHE" && tar xzf "$f" -C "$CACHE" && echo "== autotune choices restored: $(tar tzf "$f" | grep -c 'autotune\.json$') from $f"
    else echo "== autotune choices: none kept for $2"; fi ;;
  save)
    mkdir -p "${3:?output folder}" && dir=$(cd "$3" && pwd)
    [ -d "$CACHE" ] || exit 0
    (cd "$CACHE" && find . -name '*.autotune.json' | tar czf "$dir/${2:?GPU name}.tgz" -T -) ;;
  keep)
    src=${2:?results folder}/_autotune
    [ -d "$src" ] || { echo "no $src"; exit 0; }
    mkdir -p bench/tuning && mv "$src"/*.tgz bench/tuning/ && rmdir "$src" && ls -l bench/tuning ;;
  *) echo "usage: bash bench/tuning_cache.sh restore GPU | save GPU DIR | keep RESULTS" >&2; exit 2 ;;
esac
