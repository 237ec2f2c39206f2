"""Check one recording of a compose run: complete, every state and control, nothing lost.

    python .ci/check_mcap.py RUNS_DIR RUN STEPS

Reads ``RUNS_DIR/<RUN>.mcap`` (a ``/`` in the run id is a ``.`` in the name) with the project's own
reader and exits 1, naming what is wrong, unless the file is complete (footer and summary written),
its states are seqs 0..STEPS and its controls 0..STEPS-1 (so states = controls + 1), the recorder
lost none of the messages published on the run, and the plant's end summary says ``ok``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def check(runs_dir: Path, run: str, steps: int) -> list[str]:
    """What is wrong with the recording (empty when it is right)."""
    from recorder.mcapfile import read_run
    from services import keys, schema

    path = runs_dir / f"{keys.file_stem(run)}.mcap"
    if not path.is_file():
        return [f"{path}: no such recording (files there: {sorted(p.name for p in runs_dir.glob('*.mcap'))})"]
    log = read_run(path)
    bad = []
    if not log.complete:
        bad.append(f"{path.name} is not complete")
    states, controls = [s.seq for s in log.states()], [c.seq for c in log.controls()]
    if states != list(range(steps + 1)):
        bad.append(f"states: {len(states)} (seqs {states[:1]}..{states[-1:]}), expected seqs 0..{steps}")
    if controls != list(range(steps)):
        bad.append(f"controls: {len(controls)}, expected seqs 0..{steps - 1}")
    counts = json.loads(log.metadata["pide.recorder"]["counts"])
    if counts.get("lost_total") != 0:
        bad.append(f"lost_total {counts.get('lost_total')}")
    if counts.get("published", {}).get(keys.state(run)) != steps + 1:
        bad.append(f"published states {counts.get('published', {}).get(keys.state(run))}, expected {steps + 1}")
    ends = [schema.decode_summary(m.data) for m in log.of_kind("end")]
    plant = [e for e in ends if e.node == "plant"]
    if not plant or not plant[0].ok:
        bad.append(f"plant end summary: {[(e.status.value, e.reason) for e in plant] or 'none'}")
    if not bad:
        print(f"check_mcap: {path.name}: complete, {len(states)} states, {len(controls)} controls, lost 0, "
              f"ended by: {', '.join(sorted(f'{e.node} {e.status.value}' for e in ends))}")
    return bad


def main(argv: list[str]) -> int:
    if len(argv) != 3 or not argv[2].isdigit():
        print("usage: python .ci/check_mcap.py RUNS_DIR RUN STEPS", file=sys.stderr)
        return 2
    bad = check(Path(argv[0]), argv[1], int(argv[2]))
    for line in bad:
        print(f"check_mcap: {argv[1]}: {line}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
