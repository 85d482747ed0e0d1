"""Record a finished run folder for the documentation's results page.

    python docs/record_run.py RUN NAME --command "stlsynth run ..." --commit REV \
        --wall "12 min 53 s" --machine "..." --title "..."

writes ``docs/results/NAME.json``: the run's own summaries (``evaluate.json``,
``train.json``, ``clusters.json``, ``classify.json``, ``refine.json`` where present, and
``seeds.json`` of a run over several training seeds), the fraction of its optimal
trajectories that satisfy the specification and its ``config.toml``, beside how it was
made. ``docs/hooks.py`` renders every record into ``results.md`` when the site is built,
with the library's own table renderers, so the page holds what the runs wrote and nothing
typed by hand.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

SUMMARIES = ("evaluate", "train", "clusters", "classify", "refine", "seeds")


def record(run: Path, **how: str) -> dict:
    """The record of run folder ``run``: its summaries and config, with ``how`` it was made."""
    out: dict = dict(how)
    out["config_toml"] = (run / "config.toml").read_text(encoding="utf-8")
    for name in SUMMARIES:
        path = run / f"{name}.json"
        if path.is_file():
            out[name] = json.loads(path.read_text(encoding="utf-8"))
    if "evaluate" not in out:
        raise SystemExit(f"{run} has no evaluate.json: finish the run first")
    if (run / "optimal.npz").is_file():
        from stlsynth.data import OptimalSet

        out["optimal_satisfied"] = float(OptimalSet.load(run / "optimal.npz").satisfied.mean())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("name")
    for option in ("title", "command", "commit", "wall", "machine"):
        parser.add_argument(f"--{option}", required=True)
    args = parser.parse_args()
    how = {k: getattr(args, k) for k in ("title", "command", "commit", "wall", "machine")}
    target = Path(__file__).parent / "results" / f"{args.name}.json"
    text = json.dumps(record(args.run, **how), indent=1, allow_nan=True) + "\n"
    target.write_text(text, encoding="utf-8")
    print(target)


if __name__ == "__main__":
    main()
