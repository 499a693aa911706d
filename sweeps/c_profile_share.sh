#!/usr/bin/env bash
# Does a cheaper `c` physics profile keep what Gymnasium's exact one does? Trains SA, 2 seeds x
# 1M env steps of the cpu preset, under Euler with Gymnasium's solver options (in C the converged
# Newton solver costs nearly nothing; RK4 costs ~4x Euler), and evaluates the policies in
# Gymnasium's own v5 env (Gymnasium's RK4): the report's "in Gymnasium v5 (ratio)" column is the
# share of the return they keep. HalfCheetah is left out: Gymnasium's own profile is Euler.
# Resumable: rerun it and finished cells are read back. The exact profile's numbers: results/sa.
set -euo pipefail
cd "$(dirname "$0")/.."
for cell in MultiHopper__SA MultiWalker2d__SA MultiAnt__SA; do
  python -m sweep sa --seeds 2 --only "$cell" --out results/c_profile/euler --physics integrator=euler \
    --no-video --no-progress
done
