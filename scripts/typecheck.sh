#!/usr/bin/env bash
# The type check (mypy, settings in pyproject.toml's [tool.mypy]) over the whole `sgdapp` namespace.
# The code imports `sgdapp.app`, ... while the folders are `app/`, ...; mypy cannot follow the
# editable install's import hook, so it reads the wings through a tree of links named as installed.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
tree=.mypy_tree
mkdir -p "$tree/sgdapp"
for wing in app drivers recorder policy sim; do
  ln -sfn "../../$wing" "$tree/sgdapp/$wing"
done
MYPYPATH="$tree" .venv/bin/mypy --python-executable .venv/bin/python -p sgdapp "$@"
