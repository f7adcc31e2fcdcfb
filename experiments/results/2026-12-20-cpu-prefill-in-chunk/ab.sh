# The A/B of README "prefill in the chunk program": the CLI's default CPU job (Ant, recover,
# srlar, demo size) with the compile cache off, the old code (/work/main at ee4cbc1) and the
# new (/work/wt at 005d589, branch prefill-in-chunk) alternating; run with
# ROUNDS="1 2", then ROUNDS="3 4" (ab.log holds both).
. /work/venv/bin/activate
for round in ${ROUNDS:-1 2}; do
for v in main wt; do
  cd /work/$v
  echo "=== $v round $round $(git log --oneline -1 | cut -c1-7)"
  PYTHONPATH=/work/$v timeout 900 python -m srlar_jax.train --env ant --compile-cache none --run-dir /tmp/ab-$v-$round --overwrite 2>&1 | grep -v "warn\|Warn\|warp" | tail -8
done
done
echo ALLDONE
