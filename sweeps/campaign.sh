#!/usr/bin/env bash
# The results campaign: the `table` grid, then the `ablation` grid, at --budget cpu (1M env steps
# per run, 10 seeds), each cell in the order that completes the paper's comparisons first
# (`python -m sweep table --plan`). Resumable: rerun it and finished cells are read back, an
# interrupted one resumes from its newest checkpoint. Extra arguments go to both grids (e.g.
# --gymnasium-physics). Each grid's report and results/README.md are rewritten at its end;
# `python -m sweep table --report-only --no-video` rewrites them from what has finished so far.
# After each grid, `python -m sweeps.reproduce --missing` reruns the first evaluation interval of
# every finished cell not yet checked (results/README.md says which matched); the report pages
# count them at their next rewrite.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m sweep table --no-video "$@"
python -m sweeps.reproduce --missing results/table/*/
python -m sweep ablation --reuse results/table --no-video "$@"
python -m sweeps.reproduce --missing results/ablation/*/
