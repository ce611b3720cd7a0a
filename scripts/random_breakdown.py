"""Per-template breakdown of RandomLasso evaluations (JSON files of ``evaluate``).

Template 3 (``GF .. & GF ..``) has an empty prefix, so its "prefix done" is trivially
true; the breakdown shows completion where the prefix is not empty.
"""

from __future__ import annotations

import json
import sys


def template(spec: str) -> int:
    """The RandomLasso template (1-4) of a map's spec text."""
    body = spec.split(" & G (")[0]
    if "FG" in body:
        return 4
    if body.startswith("GF ("):
        return 3
    if "GF" in body:
        return 2
    return 1


def main(files: list[str]) -> None:
    """Print one Markdown table per file."""
    print("| policy | shield | template | maps | prefix done | mean cycles | any cost | "
          "QP not hard | stalled |")
    print("|---|---|---|---|---|---|---|---|---|")
    for f in files:
        r = json.loads(open(f).read())
        pol = r["policy"].split("/")[-2] if r["policy"].endswith(".zip") else r["policy"]
        by: dict[int, list] = {}
        for e in r["episodes"]:
            by.setdefault(template(e["map"]["spec"]), []).append(e)
        for t in sorted(by) + [0]:
            eps = r["episodes"] if t == 0 else by[t]
            n = len(eps)
            inf = sum(e.get("infeasible", 0) > 0 for e in eps)
            print(f"| {pol} | {'yes' if r['shield'] else 'no'} | {t or 'all'} | {n} | "
                  f"{sum(e['prefix_done'] for e in eps)} | "
                  f"{sum(e['cycles'] for e in eps) / n:.2f} | "
                  f"{sum(e['cost'] > 0 for e in eps)} | "
                  f"{inf if 'infeasible' in eps[0] else '-'} | "
                  f"{sum(e['stalled'] for e in eps)} |")


if __name__ == "__main__":
    main(sys.argv[1:])
