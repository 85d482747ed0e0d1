"""MkDocs hook: the results page, rendered from the recorded runs (``docs/results/*.json``,
written by ``docs/record_run.py``) with the report's own table renderers."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from stlsynth.report import table_metrics, table_seeds, table_vs_single
from stlsynth.results import EvaluateResult, SeedsResult

RESULTS = Path(__file__).parent / "results"
MARKER = "<!-- recorded runs -->"
SCENARIOS = "<!-- scenario table -->"
BENCH = Path(__file__).parents[1] / "benchmarks" / "bench_scenarios.py"


def scenario_table() -> str:
    """The table of the built-in scenarios' runs, as ``benchmarks/bench_scenarios.py
    --table --detail`` prints it from its record."""
    spec = importlib.util.spec_from_file_location("bench_scenarios", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    record = json.loads(bench.RECORD.read_text(encoding="utf-8"))
    commits = "commits" if "," in record["commit"] else "commit"
    how = f"`{record['command']}` at {commits} `{record['commit']}` on {record['machine']}:"
    return how + "\n\n" + bench.table(record, detail=True)


def records() -> dict[str, dict]:
    """Every recorded run by name, in name order."""
    return {
        p.stem: json.loads(p.read_text(encoding="utf-8")) for p in sorted(RESULTS.glob("*.json"))
    }


def metrics_table(record: dict) -> str:
    """Table V of a recorded run (markdown), as its report shows it."""
    return table_metrics(EvaluateResult.from_json(record["evaluate"]).metrics)


def render(record: dict) -> str:
    """A recorded run's section of the results page."""
    evaluate = EvaluateResult.from_json(record["evaluate"])
    lines = [
        f"## {record['title']}",
        "",
        f"`{record['command']}` at commit `{record['commit']}`, {record['wall']}, on "
        f"{record['machine']}; {evaluate.n_test} test instances, gamma = {evaluate.gamma}.",
        "",
    ]
    clusters = record.get("clusters")
    if clusters:
        sizes = " / ".join(str(s) for s in clusters["sizes"])
        satisfied = record.get("optimal_satisfied")
        share = "" if satisfied is None else f", {satisfied:.3f} of them satisfied"
        lines += [f"{clusters['n_trajectories']} optimal trajectories{share}, in "
                  f"{clusters['n_clusters']} clusters ({sizes}).", ""]  # fmt: skip
    lines += [table_metrics(evaluate.metrics), "", "Each policy against the single RNN alone:"]
    lines += ["", table_vs_single(evaluate.vs_single), ""]
    if "seeds" in record:
        seeds = SeedsResult.from_json(record["seeds"])
        lines += [f"Over {len(seeds.train_seeds)} training seeds (the first is the run above):"]
        lines += ["", table_seeds(seeds), ""]
    lines += ["Its configuration:", ""]
    lines += ["```toml", record["config_toml"].rstrip(), "```", ""]
    return "\n".join(lines)


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Replace the marker of ``results.md`` by every recorded run."""
    if page.file.src_path != "results.md":
        return markdown
    markdown = markdown.replace(SCENARIOS, scenario_table())
    return markdown.replace(MARKER, "\n".join(render(r) for r in records().values()))
