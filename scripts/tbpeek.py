"""Print the last values of a few TensorBoard scalars of runs (a monitoring helper)."""

import glob
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

TAGS = ("rollout/ep_rew_mean", "task/stage", "task/prefix_done_rate", "task/cycles",
        "safety/cost_total", "shield/intervention_rate", "train/std")
for run in sys.argv[1:]:
    files = sorted(glob.glob(f"{run}/tb/*/events*"))
    if not files:
        print(run, "no events")
        continue
    ea = EventAccumulator(files[-1])
    ea.Reload()
    print("==", run)
    for tag in TAGS:
        if tag in ea.Tags()["scalars"]:
            v = ea.Scalars(tag)
            print(f"  {tag:28s}", " ".join(f"{e.step // 1000}k:{e.value:.3g}" for e in v[-8:]))
