#!/usr/bin/env bash
# Makes the committed datasets, one environment after another on one thread, each with its own PPO budget:
#   bash datasets/collect_all.sh --overwrite Hopper-v4=1000000 Walker2d-v4=600000 HalfCheetah-v4=500000 Ant-v4=1000000
# (with no Env=steps: the paper's 1M steps for all four). It REPLACES datasets/<Env>.*.npz and <Env>.collect.json
# (`--out-dir datasets --overwrite`), so it runs only when its first argument is --overwrite; the policy snapshots go to runs/collect/<Env>.snapshots/ (not committed), logs
# to datasets/logs/<Env>.log. A plain `python datasets/collect.py` writes to a fresh folder under runs/collect/.
set -u
cd "$(dirname "$0")/.."
if [ "${1:-}" != "--overwrite" ]; then
  echo "collect_all.sh: error: it replaces the committed datasets; run it as: bash datasets/collect_all.sh --overwrite [Env=steps ...]" >&2
  exit 2
fi
shift
mkdir -p datasets/logs
jobs=("$@")
[ ${#jobs[@]} -eq 0 ] && jobs=(Hopper-v4=1000000 Walker2d-v4=1000000 HalfCheetah-v4=1000000 Ant-v4=1000000)
status=0
for job in "${jobs[@]}"; do
  env=${job%%=*}
  steps=${job#*=}
  OMP_NUM_THREADS=1 python datasets/collect.py --env-id "$env" --total-timesteps "$steps" --seed 1 \
    --out-dir datasets --overwrite --snapshot-dir "runs/collect/${env%-v4}.snapshots" \
    > "datasets/logs/${env%-v4}.log" 2>&1 || { echo "collect_all.sh: $env failed (see datasets/logs/${env%-v4}.log)" >&2; status=1; }
done
exit $status
