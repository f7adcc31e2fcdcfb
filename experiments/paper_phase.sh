#!/usr/bin/env bash
# One phase of one task under the paper protocol on a GPU, 5 seeds per method, the methods as
# processes side by side on the one GPU (each is latency-bound at 16 envs). A first call starts
# the runs; later calls on the same warm machine resume them (the replay buffers stay in runs/
# on that machine). Each call stops itself after TIME_LIMIT s; results go under $OUT.
#   METHODS="sero sac" experiments/paper_phase.sh PHASE ENV [TIME_LIMIT] [EXTRA CLI ARGS...]
#   PHASE: train (pi_pre) or recover (retraining from the shipped pi_pre)
# A policy archive over PART_SIZE (split's size, default 15M: $OUT takes files of up to 16 MiB)
# comes back as PHASE-METHOD-policy.tgz.part00, part01, ...: `cat` them back into one .tgz.
set -u
phase=${1:?train or recover}; env=${2:?task}; limit=${3:-480}; shift 3 2>/dev/null || shift $#
out=${OUT:-/tmp/out}; mkdir -p "$out"
methods=${METHODS:-sero}
n=$(wc -w <<< "$methods")
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $n, 2))")
# 5 seeds unless the extra arguments give --num-seeds (e.g. 10 for --retrain.methods srlar sac).
seeds=(--num-seeds 5)
case " $* " in *" --num-seeds "* | *" --num-seeds="*) seeds=() ;; esac
for method in $methods; do
  dir=runs/paper-$env-$phase-$method
  if [ -f "$dir/config.json" ]; then how=(--resume "$dir"); else how=(--run-dir "$dir"); fi
  python3 -m srlar_jax.train --env "$env" --phase "$phase" --retrain.method "$method" \
    "${seeds[@]}" --checkpoint-every 1000 --time-limit "$limit" "${how[@]}" "$@" \
    > "$out/$phase-$method.log" 2>&1 &
done
wait
for method in $methods; do
  dir=runs/paper-$env-$phase-$method
  # pretrained/: the best seed's networks (pi_pre, or the retrained policy); policy/: every
  # seed's SAC state, in a file of its own (a few MB) so that the metrics come back regardless.
  tar czf "$out/$phase-$method.tgz" -C "$dir" config.json metrics.csv summary.json pretrained 2>/dev/null
  policy="$out/$phase-$method-policy.tgz"
  tar czf "$policy" -C "$dir" policy 2>/dev/null
  part=${PART_SIZE:-15M}
  if [ -f "$policy" ] && [ "$(stat -c %s "$policy")" -gt "$(numfmt --from=iec "$part")" ]; then
    rm -f "$policy".part*; split -b "$part" -d "$policy" "$policy.part" && rm "$policy"
  fi
  tail -3 "$out/$phase-$method.log"
done
