#!/usr/bin/env bash
# Mutation testing of the pure science modules with mutmut 3 (pip install -e '.[test,mutation]').
#
#   bash tools/mutation.sh            # fresh run of every target module, then per-module kill rates
#   bash tools/mutation.sh --keep     # reuse the previous run's mutants/ (mutmut re-tests what changed)
#   bash tools/mutation.sh --keep NAME...   # re-run the named mutants only
#   bash tools/mutation.sh --keep --retest  # and re-test every survivor (after adding tests)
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
retest=0
if [[ "${1:-}" == "--keep" ]]; then
    keep=1
    shift
fi
if [[ "${1:-}" == "--retest" ]]; then
    retest=1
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
# a new target needs a full stats run (mutmut only maps new tests to the functions they
# call, so the functions of a new target would have none); results are kept
if [[ $keep == 1 && -f "$work/mutants/mutmut-stats.json" ]]; then
    python - "$work/mutants/pyproject.toml" pyproject.toml "$work/mutants/mutmut-stats.json" <<'PY'
import sys, tomllib
from pathlib import Path
old, new, stats = (Path(a) for a in sys.argv[1:])
def targets(p: Path) -> list[str]:
    return tomllib.loads(p.read_text("utf-8"))["tool"]["mutmut"]["only_mutate"] if p.exists() else []
if set(targets(new)) - set(targets(old)):
    print("new mutation targets: collecting the test stats again")
    stats.unlink()
PY
fi
# --retest: survivors (and mutants without tests) are tested again with the current tests
if [[ $retest == 1 ]]; then
    python - "$work/mutants" <<'PY'
import json, sys
from pathlib import Path
n = 0
for meta in Path(sys.argv[1]).rglob("*.py.meta"):
    data = json.loads(meta.read_text("utf-8"))
    codes = data["exit_code_by_key"]
    again = [k for k, c in codes.items() if c in (0, 5, 33)]
    for k in again:
        codes[k] = None
    n += len(again)
    if again:
        meta.write_text(json.dumps(data, indent=4), "utf-8")
print(f"{n} survivors to test again")
PY
fi
cp -p pyproject.toml "$work/"

cd "$work"
export PYTHONHASHSEED=0
mutmut run --max-children 1 "$@"
python "$root/tools/mutation_report.py"
