#!/usr/bin/env bash
# The results campaign: the `table` grid, then the `ablation` grid, at --budget cpu (1M env steps
# per run, 10 seeds), each cell in the order that completes the paper's comparisons first
# (`python -m sweep table --plan`). Resumable: rerun it and finished cells are read back, an
# interrupted one resumes from its newest checkpoint. Extra arguments go to both grids (e.g.
# --gymnasium-physics). Each grid's report and results/README.md are rewritten at its end;
# `python -m sweep table --report-only --no-video` rewrites them from what has finished so far.
# After each grid, `python -m sweeps.reproduce --missing` reruns the first evaluation interval of
# every finished cell not yet checked (results/README.md says which matched), and a last
# `--report-only` of each grid puts them on the pages, with the race GIFs (each task's best cell
# of the paper's method; rendered at the end, as the best cell may change until then). It writes
# under results/: give it no --out.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m sweep table --no-video "$@"
# a cell that fails its check is reported, and does not stop the training of the next grid
python -m sweeps.reproduce --missing results/table/*/ || echo "campaign: a table cell's reproduce check failed" >&2
python -m sweep ablation --reuse results/table --no-video "$@"
python -m sweeps.reproduce --missing results/ablation/*/ || echo "campaign: an ablation cell's reproduce check failed" >&2
python -m sweep table --report-only "$@"
python -m sweep ablation --report-only "$@"  # results/README.md with the last checks
