"""Run the benchmarks and write benchmarks/RESULTS.md and benchmarks/results.json.

    python -m benchmarks.run            # everything
    python -m benchmarks.run --quick    # smaller sizes, a few minutes
    python -m benchmarks.run dynamics timing   # some of them: their sections replaced, the others kept

Each benchmark is a module ``benchmarks/bench_NAME.py`` with ``run(quick) -> {"title", "markdown", "data"}``.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import pkgutil
import sys
import time
from pathlib import Path

from .common import machine_description

HERE = Path(__file__).parent


def available() -> list[str]:
    return sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules([str(HERE)]) if m.name.startswith("bench_"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help=f"benchmarks to run (default all: {', '.join(available())})")
    ap.add_argument("--quick", action="store_true", help="smaller problem sizes")
    ap.add_argument("--out", default=str(HERE), help="directory for RESULTS.md and results.json")
    ap.add_argument("--update", action="store_true",
                    help="keep the other benchmarks' sections of an existing results.json, replace only these "
                         "(the default when benchmarks are named)")
    ap.add_argument("--fresh", action="store_true",
                    help="write only the benchmarks run now, dropping the other sections")
    args = ap.parse_args(argv)
    names = args.names or available()
    # Naming some benchmarks re-measures those: the others' sections must not vanish with it.
    keep_others = (args.update or bool(args.names)) and not args.fresh
    desc = machine_description()
    out = Path(args.out)
    data = {"machine": desc, "quick": args.quick, "sections": {},
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
    if keep_others and (out / "results.json").exists():
        old = json.loads((out / "results.json").read_text())
        data["sections"] = old.get("sections", {})
        data.update({k: v for k, v in old.items() if k not in data})
    for name in names:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        t = time.perf_counter()
        res = importlib.import_module(f".bench_{name}", __package__).run(quick=args.quick)
        elapsed = time.perf_counter() - t
        data["sections"][name] = (f"## {res['title']}\n\n{res['markdown']}\n\n"
                                  f"_(benchmark `{name}`: {elapsed:.0f} s, measured {data['date']})_\n")
        data[name] = res["data"]
        print(f"  {name}: {elapsed:.1f} s", file=sys.stderr)
    pk = ", ".join(f"{k} {v}" for k, v in desc["packages"].items())
    head = (f"# speedopt benchmarks\n\nMeasured on {desc['cpu']} ({desc['cores']} cores), Python "
            f"{desc['python']}, {pk}. Command: `python -m benchmarks.run{' --quick' if args.quick else ''}` "
            f"(one benchmark: `python -m benchmarks.run NAME`). Comparisons are timed in the same run and "
            f"reported as ratios (shared, noisy machines); each timing is the best of a few repeats.\n")
    order = [n for n in available() if n in data["sections"]]
    (out / "RESULTS.md").write_text(head + "\n" + "\n".join(data["sections"][n] for n in order))
    (out / "results.json").write_text(json.dumps(data, indent=2, default=float) + "\n")
    print(f"wrote {out / 'RESULTS.md'} and {out / 'results.json'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
