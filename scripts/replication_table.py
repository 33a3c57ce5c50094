#!/usr/bin/env python3
"""The tables of a replication (`sgwam replicate`, scripts/replicate-ablations.sh).

    replication_table.py OUT_DIR   # the success-rate, grasp-rate, loss and probe tables (Markdown)

The variants and their order come from OUT_DIR/variants.tsv (each trial's name in the spec,
its job and final checkpoint), each trial's swept values and final losses from
sweeps/*.csv (`sgwam sweep export`), its rates from eval/<name>/eval.json (`sgwam-policy
eval`), the floor's from eval/random/eval.json, and its probe from probe/<name>.json
(`sgwam-trainer probe`).
"""

import csv
import json
import sys
from pathlib import Path

SUITES = ["spatial", "object", "goal", "long", "all"]
LOSSES = ["loss/act", "loss/geo", "loss/pred"]


def truthy(text):
    return text.strip().lower() == "true"


def trials(out):
    """(sweep, name, row) of every trial, in variants.tsv's order; row is its sweeps/*.csv row."""
    rows = {}
    for path in sorted((out / "sweeps").glob("*.csv")):
        with path.open() as f:
            for row in csv.DictReader(f):
                rows[row["job_id"]] = (path.stem, row)
    found = []
    with (out / "variants.tsv").open() as f:
        for variant in csv.DictReader(f, delimiter="\t"):
            # A trial the training deadline cancelled before it started has no job.
            unlaunched = (None, {"job_id": "-", "state": "not launched", "step": "0"})
            sweep, row = rows.get(variant["job"], unlaunched) if variant["job"] else unlaunched
            found.append((sweep, variant["name"], row))
    return found


def rates(path, kind="rates"):
    """suite -> rate dict for the nominal (unperturbed) episodes of one eval.json; kind is
    "rates" (success) or "grasp_rates" (grasped a goal object)."""
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    return {suite: rate for perturbation, suite, rate in data.get(kind, []) if perturbation == "none"}


def cell(rate):
    if rate is None:
        return "n/a"
    return (
        f"{100 * rate['rate']:.0f}% [{100 * rate['low']:.0f}, {100 * rate['high']:.0f}] "
        f"(n={rate['episodes']})"
    )


def table(out):
    found = trials(out)
    print("Success rate:\n")
    rate_table(out, found, "rates")
    print("\nGrasped a goal object (the first sub-task of every task):\n")
    rate_table(out, found, "grasp_rates")
    print()
    print("| variant | job | state | steps | " + " | ".join(f"final {l}" for l in LOSSES) + " |")
    print("|---|---|---|---|" + "---|" * len(LOSSES))
    for _, name, row in found:
        losses = [row.get(f"final {loss}", "") for loss in LOSSES]
        shown = [f"{float(v):.4f}" if v else "-" for v in losses]
        head = f"| {name} | {row['job_id']} | {row['state']} | {row['step']} | "
        print(head + " | ".join(shown) + " |")
    probe_table(out, found)


def probe_table(out, found):
    """What each trial's action loss reads (`sgwam-trainer probe` on the held-out store): the
    loss as recorded, its paired change when the images or the instructions are swapped
    between samples, and the open-loop error of the chunk the policy samples beside that of a
    constant chunk. Printed only when some trial was probed."""
    probes = {name: out / "probe" / f"{name}.json" for _, name, _ in found}
    if not any(path.exists() for path in probes.values()):
        return
    print("\nWhat the action loss reads (held-out store; mean ± standard error over batches):\n")
    print("| variant | held-out loss/act | images swapped | instruction swapped | sampled chunk error | constant chunk |")
    print("|---|---|---|---|---|---|")
    for name, path in probes.items():
        if not path.exists():
            print(f"| {name} | n/a | n/a | n/a | n/a | n/a |")
            continue
        report = json.loads(path.read_text())
        rows = {row["swap"]: row for row in report["rows"]}
        recorded = rows["none"]["act"]
        changes = [rows[swap]["act"]["change"] for swap in ("images", "instruction")]
        cells = [f"{change:+.4f} ± {stderr:.4f}" for change, stderr in changes]
        # The open-loop error of the sampled chunk, and of each batch's mean action (older
        # probes did not score it).
        for error in (rows["none"].get("chunk_error"), report.get("constant_chunk_error")):
            cells.append(f"{error['mean']:.4f} ± {error['stderr']:.4f}" if error else "-")
        print(f"| {name} | {recorded['mean']:.4f} ± {recorded['stderr']:.4f} | " + " | ".join(cells) + " |")


def rate_table(out, found, kind):
    """Prints the variant-by-suite table of `kind` rates of the trials `found`, then the floor."""
    print("| variant | N_q | geo | WM | actions | " + " | ".join(SUITES) + " |")
    print("|---|---|---|---|---|" + "---|" * len(SUITES))
    for _, name, row in found:
        config = {
            "N_q": row.get("n_dynamics_tokens", "8"),
            "geo": "off" if row.get("geometry_enabled") == "false" else "on",
            "WM": "off" if row.get("world_model_enabled") == "false" else "on",
            "actions": "null" if truthy(row.get("null_actions", "false")) else "real",
        }
        if config["WM"] == "off":
            config["actions"] = "-"
        measured = rates(out / "eval" / name / "eval.json", kind) or {}
        cells = [cell(measured.get(suite)) for suite in SUITES]
        print(f"| {name} | " + " | ".join(config.values()) + " | " + " | ".join(cells) + " |")
    floor = rates(out / "eval" / "random" / "eval.json", kind)
    if floor is not None:
        cells = [cell(floor.get(suite)) for suite in SUITES]
        print("| SG-WAM, random weights | 8 | - | - | - | " + " | ".join(cells) + " |")


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    table(Path(sys.argv[1]))


if __name__ == "__main__":
    main()
