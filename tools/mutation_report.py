"""Per-module kill rates of the last mutmut run (run from build/mutation/, by tools/mutation.sh).

Reads mutmut's own result files (mutants/<source>.meta: mutant name -> exit code), classifies
each exit code as mutmut does (``mutmut.stats.status_by_exit_code``) and prints, per target
module: mutants, killed (tests failed, or a timeout: the mutant made them loop), survived,
of those the equivalent ones, no tests (no selected test calls the function), not run, and
the kill rate of the non-equivalent mutants tested:
killed / (killed + survived + no tests - equivalent).

Equivalent survivors are listed, each with its reason, in tools/mutation_equivalent.txt
(``name  # why``); a name listed there that is killed, or no longer exists, is reported so
the list does not go stale. ``mutmut show NAME`` in build/mutation/ prints a mutant's diff.
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

from mutmut.stats import status_by_exit_code

EQUIVALENT = Path(__file__).with_name("mutation_equivalent.txt")


def load_equivalent() -> dict[str, str]:
    out: dict[str, str] = {}
    for line in EQUIVALENT.read_text("utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, _, why = line.partition("#")
        out[name.strip()] = why.strip()
    return out


def main() -> int:
    cfg = tomllib.loads(Path("pyproject.toml").read_text("utf-8"))["tool"]["mutmut"]
    targets: list[str] = cfg["only_mutate"]
    equivalent = load_equivalent()
    cols = ("mutants", "killed", "survived", "equiv", "no tests", "not run")
    total = dict.fromkeys(cols, 0)
    survivors: list[str] = []
    odd: list[str] = []
    seen: set[str] = set()
    print(f"{'module':<28}" + "".join(f"{c:>9}" for c in cols) + f"{'kill rate':>11}")

    def row(name: str, c: dict[str, int]) -> None:
        tested = c["killed"] + c["survived"] + c["no tests"] - c["equiv"]
        rate = f"{100.0 * c['killed'] / tested:.1f} %" if tested else "-"
        print(f"{name:<28}" + "".join(f"{c[k]:>9}" for k in cols) + f"{rate:>11}")

    for target in targets:
        module = target.removeprefix("src/").removesuffix(".py").replace("/", ".")
        meta = Path("mutants") / (target + ".meta")
        if not meta.exists():
            print(f"{module}: no results (not run?)")
            continue
        codes: dict[str, int | None] = json.loads(meta.read_text("utf-8"))["exit_code_by_key"]
        c = dict.fromkeys(cols, 0)
        c["mutants"] = len(codes)
        for name, code in codes.items():
            seen.add(name)
            status = status_by_exit_code[code]
            if status in ("killed", "timeout"):
                c["killed"] += 1
                if name in equivalent:
                    odd.append(f"{name}: listed as equivalent but killed")
            elif status == "survived":
                c["survived"] += 1
                if name in equivalent:
                    c["equiv"] += 1
                else:
                    survivors.append(name)
            elif status == "no tests":
                c["no tests"] += 1
                if name in equivalent:
                    c["equiv"] += 1
                else:
                    survivors.append(f"{name} (no tests)")
            elif status == "not checked":
                c["not run"] += 1
            else:
                odd.append(f"{name}: {status} (exit {code})")
        for k in cols:
            total[k] += c[k]
        row(module, c)
    row("all", total)
    odd += [
        f"{name}: listed as equivalent, no such mutant" for name in equivalent if name not in seen
    ]
    if survivors:
        print("\nsurvived, not listed as equivalent:")
        print("\n".join(f"  {s}" for s in sorted(survivors)))
    if odd:
        print("\nto look at:")
        print("\n".join(f"  {s}" for s in sorted(odd)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
