#!/usr/bin/env bash
# Mutation testing of the pure science modules with mutmut 3 (pip install -e '.[test,mutation]').
#
#   bash tools/mutation.sh            # fresh run of every target module, then per-module kill rates
#   bash tools/mutation.sh --keep     # reuse the previous run's mutants/ (mutmut re-tests what changed)
#   bash tools/mutation.sh --keep NAME...   # re-run the named mutants only
#
# mutmut names a mutant after its file's path relative to where it runs, and puts
# mutants/ (or mutants/src) first on sys.path. This repository's folders are installed
# under the delayfleet namespace by setuptools (package-dir: agent/ -> delayfleet.agent),
# which mutmut cannot follow, so this script lays out the installed tree once more, as
# real files, in build/mutation/src/delayfleet/ (with tests/ and pyproject.toml beside it)
# and runs mutmut there: src/delayfleet/agent/filters.py gives module delayfleet.agent.filters,
# which is the name the tests import (the editable install's finder comes after sys.path).
# The targets, the tests and the rest of the configuration are in [tool.mutmut] of
# pyproject.toml. One worker only (--max-children 1): the machine's two cores are shared.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
work=build/mutation

keep=0
if [[ "${1:-}" == "--keep" ]]; then
    keep=1
    shift
fi

if [[ $keep == 0 ]]; then
    rm -rf "$work"
fi
mkdir -p "$work"
rm -rf "$work/src" "$work/tests" "$work/pyproject.toml"
mkdir -p "$work/src/delayfleet"
cp -p common/*.py common/py.typed "$work/src/delayfleet/"
for d in agent world netem launch analysis scenarios; do
    mkdir -p "$work/src/delayfleet/$d"
    find "$d" -maxdepth 1 -type f \( -name '*.py' -o -name '*.toml' \) -exec cp -p {} "$work/src/delayfleet/$d/" \;
done
mkdir -p "$work/tests"
(cd tests && find . -name '*.py' -not -path './fleet/*' -exec cp -p --parents {} "$root/$work/tests/" \;)
cp -p pyproject.toml "$work/"

cd "$work"
export PYTHONHASHSEED=0
mutmut run --max-children 1 "$@"
python "$root/tools/mutation_report.py"
