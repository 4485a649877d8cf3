#!/usr/bin/env bash
# Makes the 12 datasets, one environment after another on one thread: bash datasets/collect_all.sh STEPS
set -u
cd "$(dirname "$0")/.."
steps=${1:-1000000}
for env in Hopper-v4 Walker2d-v4 HalfCheetah-v4 Ant-v4; do
  OMP_NUM_THREADS=1 python datasets/collect.py --env-id "$env" --total-timesteps "$steps" --seed 1 \
    > "datasets/logs/${env%-v4}.log" 2>&1
done
