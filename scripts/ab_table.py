"""Table of an A/B run of scripts/ab_bench.sh: median and minimum over the runs of each
side's bench medians (single-env figures), and the change B vs A.

    python scripts/ab_table.py OUT_PREFIX [OUT_PREFIX ...]
"""

import glob
import json
import statistics as st
import sys

KEYS = [f"{s}.{m}.median" for s in ("surveillance", "swarm10", "swarm20")
        for m in ("shielded_env_step_us", "raw_env_step_us", "shield_us", "alg2_control_us")]


def main(prefixes):
    """Print the table of the runs under ``prefixes``."""
    res = {}
    for side in ("a", "b"):
        runs = [json.load(open(f)) for p in prefixes
                for f in sorted(glob.glob(f"{p}_{side}_*.json"))]
        res[side] = {k: [r[k] for r in runs] for k in KEYS}
    print(f"runs per side: {len(res['a'][KEYS[0]])}")
    print("| metric (us) | A median | B median | change | A min | B min | change |")
    print("|---|---|---|---|---|---|---|")
    for k in KEYS:
        a, b = res["a"][k], res["b"][k]
        ma, mb, na, nb = st.median(a), st.median(b), min(a), min(b)
        print(f"| {k[:-7]} | {ma:.1f} | {mb:.1f} | {100 * (mb - ma) / ma:+.1f} % | {na:.1f} | "
              f"{nb:.1f} | {100 * (nb - na) / na:+.1f} % |")


if __name__ == "__main__":
    main(sys.argv[1:])
