"""Print the Markdown comparison table of evaluation JSON files (``format_table``)."""

from __future__ import annotations

import json
import sys

from agents.evaluate import format_table, summarize

if __name__ == "__main__":
    results = [json.loads(open(f).read()) for f in sys.argv[1:]]
    for r in results:  # recompute, so older files get every summary key
        r["summary"] = summarize(r["episodes"])
    print(format_table(results))
