"""Reads a run folder's TensorBoard event files back with the `tensorboard` package, the way
TensorBoard itself does, and prints one JSON object: for every scalar tag, the steps of its
records in file order (raw, so a doubled segment would show) and the values TensorBoard's
EventAccumulator serves for it.

    python tensorboard_events.py runs/Hopper-v4-ptn-d2-s0-...
"""

import json
import pathlib
import sys

from tensorboard.backend.event_processing import event_accumulator, event_file_loader


def main():
    run = pathlib.Path(sys.argv[1])
    files = sorted(run.glob("events.out.tfevents.*"))
    if not files:
        sys.exit(f"no events.out.tfevents.* in {run}")
    raw = {}
    for path in files:
        for event in event_file_loader.EventFileLoader(str(path)).Load():
            for value in event.summary.value:
                raw.setdefault(value.tag, []).append(event.step)
    accumulator = event_accumulator.EventAccumulator(str(run), size_guidance={"scalars": 0})
    accumulator.Reload()
    served = {
        tag: [[s.step, s.value] for s in accumulator.Scalars(tag)]
        for tag in accumulator.Tags()["scalars"]
    }
    print(json.dumps({"files": len(files), "raw_steps": raw, "scalars": served}))


if __name__ == "__main__":
    main()
