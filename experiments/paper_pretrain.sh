#!/usr/bin/env bash
# The paper-protocol training phase of one task on a GPU: SeRO's dropout actor and plain SAC,
# 5 seeds each, as two processes side by side on the one GPU (each is latency-bound at 16 envs).
# A first call starts both runs; later calls on the same warm machine resume them (the
# replay buffers stay in runs/ on that machine). Each call stops itself after TIME_LIMIT s.
#   experiments/paper_pretrain.sh ENV [TIME_LIMIT]      (results under $OUT)
set -u
env=${1:?task}; limit=${2:-480}; out=${OUT:-/tmp/out}; mkdir -p "$out"
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
for method in ${METHODS:-sero sac}; do
  dir=runs/paper-$env-train-$method
  if [ -f "$dir/config.json" ]; then how=(--resume "$dir"); else how=(--run-dir "$dir"); fi
  python3 -m srlar_jax.train --env "$env" --phase train --retrain.method "$method" \
    --num-seeds 5 --checkpoint-every 1000 --time-limit "$limit" "${how[@]}" \
    > "$out/$method.log" 2>&1 &
done
wait
for method in ${METHODS:-sero sac}; do
  dir=runs/paper-$env-train-$method
  tar czf "$out/$method.tgz" -C "$dir" config.json metrics.csv summary.json pretrained 2>/dev/null
  tail -4 "$out/$method.log"
done
