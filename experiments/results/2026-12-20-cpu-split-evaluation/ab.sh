# The A/B of --split-evaluation (README "Compiled programs"): the CLI's default CPU job (Ant, recover,
# srlar, demo size) with the compile cache off, at 82926ec (before the default changed), joined and split
# alternating, three rounds, one process at a time on the 2-core machine. Output: ab.log.
. /work/venv/bin/activate
cd /work/main
for round in ${ROUNDS:-1 2 3}; do
for v in joined split; do
  # ab.log came from this with extra="" for joined (the default at 82926ec); both named now.
  extra="--no-split-evaluation"; [ $v = split ] && extra="--split-evaluation"
  echo "=== $v round $round $(git log --oneline -1 | cut -c1-7) $(date +%T)"
  timeout 900 python -m srlar_jax.train --env ant --compile-cache none $extra --run-dir /tmp/split/run-$v-$round --overwrite 2>&1 | grep -v "warn\|Warn\|warp" | tail -8
done
done
echo ALLDONE
