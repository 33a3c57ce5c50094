"""The losses of `sgwam-trainer bench` runs over the same steps, side by side.

    python3 bench/compare_losses.py REFERENCE.jsonl REPEAT.jsonl CANDIDATE.jsonl

Each file holds the JSON lines of one bench run (one configuration). Prints each run's step
time and model step, then the largest and the mean absolute difference of the candidate's
per-step total loss from the reference's, beside the repeat's: a candidate whose difference
is of the repeat's size agrees within the reference's own run-to-run noise.
"""

import json
import sys


def first_line(path):
    with open(path) as f:
        for line in f:
            if line.strip():
                return json.loads(line)
    raise SystemExit(f"{path}: no bench line (did the run fail? see its .txt)")


def differences(a, b):
    n = min(len(a), len(b))
    diffs = [abs(x - y) for x, y in zip(a[:n], b[:n])]
    return max(diffs), sum(diffs) / n, n


def main(paths):
    if len(paths) != 3:
        raise SystemExit(__doc__)
    runs = [(path, first_line(path)) for path in paths]
    print(f"{'run':<40} {'step ms':>9} {'model step ms':>14} {'execution':>10} {'shapes':>7}")
    for path, line in runs:
        print(
            f"{path.rsplit('/', 1)[-1]:<40} {1e3 * line['step_s']:>9.1f} "
            f"{1e3 * line['model_step_s']:>14.1f} {str(line.get('step_execution')):>10} "
            f"{line.get('captured_shapes', 0):>7}"
        )
    reference = runs[0][1]["losses"]
    for path, line in runs[1:]:
        worst, mean, n = differences(reference, line["losses"])
        print(f"{path.rsplit('/', 1)[-1]}: over {n} steps, max |dL| {worst:.3e}, mean {mean:.3e}")


if __name__ == "__main__":
    main(sys.argv[1:])
