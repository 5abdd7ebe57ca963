"""Falls of a learned stage, from the metrics.csv of each run of a curriculum sweep.

A run has learned its stage's target once its training success (the learner's rolling mean over
recent episodes) first reaches 0.9. A fall is training success below 0.3 after that; it ends when
success is back at 0.9. For each run this prints when the target was learned and each fall (where,
how long, the entropy and value loss just before), and for the sweep the falls, those that lasted
more than 20 k env steps, and the share of metrics rows after learning with success below 0.5.
Meant for deploy/first-stage-stress.toml (a metrics row per update); the standard library only.

    python3 examples/stage_falls.py runs/first-stage-stress [OTHER_SWEEP ...]
"""

import csv
import glob
import os
import re
import sys

LEARNED, FALLEN, LOW, LONG = 0.9, 0.3, 0.5, 20_000


def run_falls(rows):
    """(env steps when learned or None, [(fell at, back at or None, rows before the fall)])."""
    learned, falls, fell = None, [], None
    for i, r in enumerate(rows):
        s, t = float(r["success"]), int(r["env_steps"])
        if learned is None:
            learned = t if s >= LEARNED else None
        elif fell is None and s < FALLEN:
            fell = (t, rows[max(0, i - 60):i])
        elif fell is not None and s >= LEARNED:
            falls.append((fell[0], t, fell[1]))
            fell = None
    if fell is not None:
        falls.append((fell[0], None, fell[1]))
    return learned, falls


def sweep(out):
    paths = glob.glob(os.path.join(out, "runs", "*", "metrics.csv"))
    if not paths:
        sys.exit(f"{out}: no runs/*/metrics.csv (the sweep's --out folder?)")
    n_falls = n_long = low = post = 0
    learned_at = []
    # Runs in seed order (none-s2 before none-s10).
    for path in sorted(paths, key=lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p)]):
        rows = [r for r in csv.DictReader(open(path)) if r["stage"] == "0"]
        learned, falls = run_falls(rows)
        if learned is not None:
            learned_at.append(learned)
            after = [r for r in rows if int(r["env_steps"]) > learned]
            post += len(after)
            low += sum(float(r["success"]) < LOW for r in after)
        n_falls += len(falls)
        n_long += sum(back is None or back - at > LONG for at, back, _ in falls)
        desc = []
        for at, back, before in falls:
            h = min(float(r["entropy"]) for r in before)
            v = max(float(r["value_loss"]) for r in before)
            desc.append(f"fell at {at // 1000} k (entropy ≥ {h:.2f} nats, value loss ≤ {v:.2f} just before), "
                        + (f"back at {back // 1000} k" if back else "not back"))
        name = os.path.basename(os.path.dirname(path))
        when = f"{learned // 1000} k" if learned is not None else "never"
        print(f"{name}: learned at {when}" + ("; " + "; ".join(desc) if desc else ""))
    learned_at.sort()
    median = f"{learned_at[len(learned_at) // 2] // 1000} k" if learned_at else "–"
    print(f"{out}: {len(paths)} runs, learned in {len(learned_at)} (median {median}); {n_falls} falls, "
          f"{n_long} lasting > {LONG // 1000} k steps; {100 * low / max(post, 1):.2f} % of the rows after "
          f"learning below {LOW} success")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for out in sys.argv[1:]:
        sweep(out)
