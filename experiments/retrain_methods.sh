#!/usr/bin/env bash
# Retrain one task from its shipped pi_pre with several methods, one after another on one GPU
# (never side by side: time-slicing one card distorts every run's throughput), on the same
# seeds. Each run's directory (checkpoints left out) is packed into $OUT/<env>-<method>.tar.gz,
# and each snapshot kept by --policy-every into its own $OUT/<env>-<method>-chunk_NNNNN.tar.gz
# (a device call returns files of at most 16 MiB, 8 of them: keep snapshots few).
# The whole run state is checkpointed only at the end or when the time limit stops a run
# (--checkpoint-every 1000): a full Ant state holds a ~1 GB replay buffer per seed.
#
#   experiments/retrain_methods.sh ENV TIME_LIMIT_S METHOD [METHOD ...] -- [extra CLI flags]
#
# e.g. experiments/retrain_methods.sh ant 240 srlar sac -- --num-seeds 2 --total-env-steps 5000000
# TAG=name appends -name to each run's directory and tarball (variants of one method).
set -euo pipefail
env=$1; limit=$2; shift 2
methods=()
while [[ $# -gt 0 && $1 != "--" ]]; do methods+=("$1"); shift; done
[[ $# -gt 0 ]] && shift
out=${OUT:-runs}
mkdir -p runs "$out"
for m in "${methods[@]}"; do
  name=$env-$m${TAG:+-$TAG}
  dir=runs/$name
  python -m srlar_jax.train --env "$env" --phase recover --size full --retrain.method "$m" \
    --time-limit "$limit" --keep-checkpoints 1 --checkpoint-every 1000 --run-dir "$dir" --overwrite "$@" \
    2>&1 | grep -v -E "UserWarning|warnings.warn|Failed to import" | tee "$dir.log" || true
  cp "$dir.log" "$dir/" 2>/dev/null || true
  tar -czf "$out/$name.tar.gz" --exclude=checkpoints --exclude=policies --exclude=pretrained \
    --exclude=tensorboard -C runs "$name"
  for snap in "$dir"/policies/chunk_*; do
    if [[ -d $snap ]]; then
      tar -czf "$out/$name-$(basename "$snap").tar.gz" -C runs "$name/policies/$(basename "$snap")"
    fi
  done
done
