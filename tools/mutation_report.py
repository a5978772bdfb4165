"""Per-module kill rates of the last mutmut run (run from build/mutation/, by tools/mutation.sh).

Reads mutmut's own result files (mutants/<source>.meta: mutant name -> exit code) and
prints, per target module: mutants, killed, survived, other (timeout, no tests, not
checked...), the kill rate, then the overall rate and the names of the survivors
(``mutmut show NAME`` in build/mutation/ prints a survivor's diff).
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

KILLED = {1, 3}  # pytest failed (1) or errored (3): the tests noticed
SURVIVED = {0}


def main() -> int:
    cfg = tomllib.loads(Path("pyproject.toml").read_text("utf-8"))["tool"]["mutmut"]
    targets: list[str] = cfg["only_mutate"]
    total = {"mutants": 0, "killed": 0, "survived": 0, "other": 0}
    survivors: list[str] = []
    others: list[str] = []
    print(
        f"{'module':<32} {'mutants':>7} {'killed':>7} {'survived':>8} {'other':>6} {'kill rate':>9}"
    )
    for target in targets:
        meta = Path("mutants") / (target + ".meta")
        if not meta.exists():
            print(f"{target}: no results (not run?)")
            continue
        codes: dict[str, int | None] = json.loads(meta.read_text("utf-8"))["exit_code_by_key"]
        n = len(codes)
        killed = sum(1 for c in codes.values() if c in KILLED)
        survived = [k for k, c in codes.items() if c in SURVIVED]
        other = [f"{k} (exit {c})" for k, c in codes.items() if c not in KILLED | SURVIVED]
        survivors += survived
        others += other
        for key, v in (("mutants", n), ("killed", killed), ("survived", len(survived))):
            total[key] += v
        total["other"] += len(other)
        rate = f"{100.0 * killed / n:.1f} %" if n else "-"
        module = target.removeprefix("src/").removesuffix(".py").replace("/", ".")
        print(f"{module:<32} {n:>7} {killed:>7} {len(survived):>8} {len(other):>6} {rate:>9}")
    n = total["mutants"]
    rate = f"{100.0 * total['killed'] / n:.1f} %" if n else "-"
    print(
        f"{'all':<32} {n:>7} {total['killed']:>7} {total['survived']:>8} {total['other']:>6} {rate:>9}"
    )
    if survivors:
        print("\nsurvived:")
        print("\n".join(f"  {s}" for s in sorted(survivors)))
    if others:
        print("\nneither killed nor survived:")
        print("\n".join(f"  {s}" for s in sorted(others)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
