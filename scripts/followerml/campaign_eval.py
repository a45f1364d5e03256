"""The campaign's record of its checkpoints on the labelled webcam frames
(``models/CAMPAIGN/webcam_eval.json``), which ``scripts/campaign eval`` appends to: one entry per
scoring, with the passes each run had done, the date, a note, and what ``followerml label
eval`` and ``followerml label flight`` wrote. Those are the figures issue 12 tunes the campaign
on, so the file keeps every entry and never rewrites an earlier one."""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path
from typing import Any, Sequence

RUNS = ("siamese", "baseline")
#: campaign2 starts from the shipped weights, trained for this many passes before it.
PAST_THE_SHIPPED = {"campaign2": 550016}


def new_record(campaign: str) -> dict[str, Any]:
    """An empty record for ``campaign``."""
    return {"labels": "scripts/followerml/labels/webcam_square.json",
            "what": f"{campaign} checkpoints on the labelled webcam frames: followerml label eval (every blob, "
                    "largest picked) and followerml label flight (the flight binary's own pick, track mode); "
                    "exported with --area-gain none",
            "history": []}


def entry(campaign: str, passes: dict[str, int], label_eval: dict, label_flight: Sequence[dict], note: str,
          date: str | None = None) -> dict[str, Any]:
    """One scoring: ``label_eval`` is what ``label eval --json`` wrote (both models),
    ``label_flight`` what each ``label flight --json`` wrote. Raises ValueError when a run's
    passes are missing or a file holds no model."""
    missing = [n for n in RUNS if not isinstance(passes.get(n), int)]
    if missing:
        raise ValueError(f"no passes for {', '.join(missing)}")
    evals = label_eval.get("models") or []
    flights = [m for doc in label_flight for m in (doc.get("models") or [])]
    if len(evals) != len(RUNS) or len(flights) != len(RUNS):
        raise ValueError(f"expected {len(RUNS)} models in label eval and label flight, got {len(evals)} and {len(flights)}")
    out: dict[str, Any] = {"campaign_passes": {n: passes[n] for n in RUNS},
                           "date": date or datetime.date.today().isoformat(),
                           "command": "scripts/campaign eval", "note": note,
                           "label_eval": evals, "label_flight": flights}
    if campaign in PAST_THE_SHIPPED:
        out["past_the_shipped"] = PAST_THE_SHIPPED[campaign]
    return out


def append(record_path: Path, campaign: str, new: dict[str, Any]) -> dict[str, Any]:
    """Appends ``new`` to the record at ``record_path`` (made when absent) and returns it."""
    doc = json.loads(record_path.read_text()) if record_path.exists() else new_record(campaign)
    doc.setdefault("history", []).append(new)
    record_path.write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m followerml.campaign_eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--campaign", required=True)
    ap.add_argument("--eval-dir", required=True, type=Path,
                    help="where label_eval.json and label_flight_NAME.json were written")
    ap.add_argument("--note", default="")
    a = ap.parse_args(argv)
    models = Path("models") / a.campaign
    try:
        passes = {n: json.loads((models / n / "progress.json").read_text())["passes_done"] for n in RUNS}
        new = entry(a.campaign, passes, json.loads((a.eval_dir / "label_eval.json").read_text()),
                    [json.loads((a.eval_dir / f"label_flight_{n}.json").read_text()) for n in RUNS], a.note)
    except (OSError, KeyError, ValueError) as e:
        print(f"campaign eval: {e}", file=sys.stderr)
        return 1
    append(models / "webcam_eval.json", a.campaign, new)
    print(f"campaign: appended the figures at {passes} passes to {models / 'webcam_eval.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
