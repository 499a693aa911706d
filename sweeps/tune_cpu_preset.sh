#!/usr/bin/env bash
# The tuning behind the `cpu` preset (ppo.config.CPU_1M): 2 seeds, 1M env steps, on SA and on
# 3A-Sh-Decent-Comp of each table task, candidates as `--set` overrides of the preset, each in
# its own folder under results/tuning/. Resumable: rerun it and finished cells are read back.
# `python -m sweeps.tuning` tabulates what it wrote (results/tuning/tuning.md).
set -euo pipefail
cd "$(dirname "$0")/.."
run() {  # run CANDIDATE GLOB [--set F=V ...]
  local name=$1 only=$2; shift 2
  python -m sweep table --seeds 2 --only "$only" --out "results/tuning/$name" --no-video --no-progress "$@"
}
run cpu 'Multi*__SA'
run cpu 'MultiHopper__3A-Sh-Decent-Comp'
run gaussian 'MultiHalfCheetah__SA' --set distribution=gaussian
run gamma0.99 'MultiHopper__SA' --set gamma=0.99
run gamma0.99 'MultiWalker2d__SA' --set gamma=0.99
run cpu 'Multi*__3A-Sh-Decent-Comp'
