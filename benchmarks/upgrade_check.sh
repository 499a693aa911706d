#!/usr/bin/env bash
# The next upgrade attempt in one command: the newest published stack, in a throwaway virtual
# environment, on the case that deadlocked jax 0.10.2 (an MJX world of 3 Walker2d robots, stepped
# by tests/test_env_semantics.py) and then on the whole suite. The project's pins stay as they are
# until this passes (README: pinned versions).
#
#   bash benchmarks/upgrade_check.sh [PYTHON]      # default: python3.12 (jax >= 0.11 needs it)
#
# Under Python 3.11 the newest jax pip offers is 0.10.x, the deadlocking one.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${1:-python3.12}
HANG_S=600  # the deadlock is a hang: a case that runs in under a minute on 2 cores
VENV="$(mktemp -d)/venv"
"$PYTHON" -m venv "$VENV"
. "$VENV/bin/activate"
python -m pip install --quiet --upgrade pip
python -m pip install --quiet --no-deps -e .
# every dependency of pyproject.toml (and the test extra), its pin dropped: the newest pip resolves
UNPINNED=$(python - <<'EOF'
import re, tomllib
project = tomllib.load(open("pyproject.toml", "rb"))["project"]
deps = project["dependencies"] + project["optional-dependencies"]["test"]
print(" ".join(re.split(r"[=<>!~]", d.replace(" ", ""))[0] for d in deps if not d.startswith("torch")))
EOF
)
# shellcheck disable=SC2086
python -m pip install --quiet $UNPINNED "torch==2.13.0"
python -m pip list 2>/dev/null | grep -iE "^(jax|jaxlib|flax|optax|orbax-checkpoint|distrax|mujoco|mujoco-mjx|numpy) "
echo "the case that deadlocked jax 0.10.2 (a hang ends at ${HANG_S} s):"
timeout "$HANG_S" python -m pytest -q -p no:cacheprovider tests/test_env_semantics.py
echo "the whole suite:"
python -m pytest -n 2 --dist loadgroup -q -p no:cacheprovider
