"""`tfvpr-pipeline compare RUN1 RUN2 ...`: the final metrics of several runs side by side, and the paper's
ablation layout (SPTM, +A, +F, +A+F, supervised) per dataset, as a terminal table and as Markdown.

Only the files a run publishes are read: RUN/run.json (variant, dataset, epochs) and RUN/report/metrics.json
(written by the evaluate stage when the dataset has ground-truth poses).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from schemas.errors import PipelineError

# The paper's ablation rows, in its order: variant name -> row label.
ABLATION_ROWS = {"sptm": "SPTM", "sptm+a": "+A", "sptm+f": "+F", "tfvpr": "+A+F (TF-VPR)",
                 "supervised": "supervised"}


@dataclass
class RunSummary:
    """What compare needs of one run directory."""
    path: Path
    name: str
    dataset: str
    variant: str
    epochs: int | None
    frames: int | None
    metrics: dict | None  # report/metrics.json, None when the run has no evaluation
    note: str | None = None  # why metrics are absent


def _nested(data: dict, *keys: str):
    for key in keys:
        if not isinstance(data, dict) or key not in data:
            return None
        data = data[key]
    return data


# (header, how to read it from metrics.json, shown as a percentage)
Column = tuple[str, Callable[[dict], float | int | None], bool]
METRIC_COLUMNS: list[Column] = [
    ("R@1", lambda m: _nested(m, "final", "recall@1"), True),
    ("R@5", lambda m: _nested(m, "final", "recall@5"), True),
    ("R@10", lambda m: _nested(m, "final", "recall@10"), True),
    ("HD", lambda m: _nested(m, "final", "hd_mean"), True),
    ("HD diverse-GT", lambda m: _nested(m, "final", "hd_mean_diverse_gt"), True),
    ("verified precision", lambda m: _nested(m, "edges", "verified", "precision"), True),
    ("verified edges", lambda m: _nested(m, "edges", "verified", "n_edges"), False),
    ("revisit coverage", lambda m: _nested(m, "revisit_coverage", "verified", "share"), True),
]
ABLATION_COLUMNS = [c for c in METRIC_COLUMNS if c[0] in ("R@1", "R@5", "R@10", "HD")]


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise PipelineError(f"unreadable ({exc})", where=path) from None
    if not isinstance(data, dict):
        raise PipelineError("expected a JSON object", where=path)
    return data


def _missing_metrics_note(run_dir: Path) -> str:
    """Why a run has no report/metrics.json, as far as its published files tell."""
    frames = run_dir / "export" / "frames.parquet"
    if not frames.is_file():
        return "no metrics: the run has not finished (no export/)"
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        gt_x = pq.read_table(frames, columns=["gt_x"]).column("gt_x")
    except (OSError, KeyError, pa.ArrowException):  # an odd table: the run still lacks metrics, say that
        return "no metrics (report/metrics.json absent)"
    if gt_x.null_count == len(gt_x):
        return "no metrics: the dataset has no ground-truth poses (evaluation skipped)"
    return "no metrics: the evaluate stage has not finished (report/metrics.json absent)"


def read_run(run_dir: Path) -> RunSummary:
    """A run directory's summary; PipelineError when `run_dir` is not a run directory."""
    run_dir = Path(run_dir)
    info_path = run_dir / "run.json"
    if not info_path.is_file():
        raise PipelineError("not a run directory (no run.json)", where=run_dir)
    info = _read_json(info_path)
    dataset = str(info.get("dataset") or "?")
    epochs = _nested(info, "config", "run", "epochs")
    metrics_path = run_dir / "report" / "metrics.json"
    metrics = _read_json(metrics_path) if metrics_path.is_file() else None
    return RunSummary(path=run_dir, name=run_dir.name or str(run_dir), dataset=Path(dataset).name or dataset,
                      variant=str(info.get("variant") or _nested(info, "config", "run", "variant") or "?"),
                      epochs=int(epochs) if isinstance(epochs, int) else None,
                      frames=info.get("frames") if isinstance(info.get("frames"), int) else None,
                      metrics=metrics, note=None if metrics is not None else _missing_metrics_note(run_dir))


def read_runs(run_dirs: list[Path]) -> list[RunSummary]:
    if not run_dirs:
        raise PipelineError("compare needs at least one run directory")
    summaries = [read_run(Path(d)) for d in run_dirs]
    # two runs with one folder name (runs/a/x, runs/b/x): name them by path instead
    names = [s.name for s in summaries]
    for s in summaries:
        if names.count(s.name) > 1:
            s.name = str(s.path)
    return summaries


def _cell(value, percent: bool) -> str:
    if value is None:
        return "—"
    if isinstance(value, float) and value != value:  # NaN: e.g. no diverse-GT queries
        return "n/a"
    if percent:
        return f"{100.0 * float(value):.1f}"
    return str(int(value)) if float(value).is_integer() else f"{float(value):.3f}"


def metrics_table(summaries: list[RunSummary]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the all-runs table (one row per run, '—' where a run has no metrics)."""
    header = ["run", "dataset", "variant", "epochs"] + [c[0] for c in METRIC_COLUMNS]
    rows = []
    for s in summaries:
        cells = [_cell(get(s.metrics), pct) if s.metrics is not None else "—" for _, get, pct in METRIC_COLUMNS]
        rows.append([s.name, s.dataset, s.variant, "—" if s.epochs is None else str(s.epochs)] + cells)
    return header, rows


def ablation_tables(summaries: list[RunSummary]) -> list[tuple[str, list[str], list[list[str]]]]:
    """Per dataset: (dataset, header, rows) in the paper's row order, only variants present with metrics.
    Several runs of one variant on one dataset (other epochs, seeds) each get a row, named by run."""
    tables = []
    datasets = list(dict.fromkeys(s.dataset for s in summaries if s.metrics is not None))
    for dataset in datasets:
        rows = []
        for variant, label in ABLATION_ROWS.items():
            runs = [s for s in summaries if s.dataset == dataset and s.variant == variant and s.metrics is not None]
            for s in runs:
                row_label = label if len(runs) == 1 else f"{label} ({s.name})"
                rows.append([row_label, "—" if s.epochs is None else str(s.epochs)]
                            + [_cell(get(s.metrics), pct) for _, get, pct in ABLATION_COLUMNS])
        if rows:
            tables.append((dataset, ["method", "epochs"] + [c[0] for c in ABLATION_COLUMNS], rows))
    return tables


def notes(summaries: list[RunSummary]) -> list[str]:
    return [f"{s.name}: {s.note}" for s in summaries if s.note]


PERCENT_NOTE = "Recall, HD, precision and coverage in %; '—' = not available."


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    def line(cells):
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    return [line(header), "|" + "|".join("---" for _ in header) + "|"] + [line(r) for r in rows]


def render_markdown(summaries: list[RunSummary]) -> str:
    header, rows = metrics_table(summaries)
    lines = ["# Run comparison", "", PERCENT_NOTE, ""] + _markdown_table(header, rows)
    extra = notes(summaries)
    if extra:
        lines += [""] + [f"- {n}" for n in extra]
    for dataset, a_header, a_rows in ablation_tables(summaries):
        lines += ["", f"## Ablation: {dataset}", ""] + _markdown_table(a_header, a_rows)
    return "\n".join(lines) + "\n"


def print_tables(summaries: list[RunSummary], console=None) -> None:
    """The same tables as render_markdown, drawn with rich."""
    from rich.console import Console
    from rich.table import Table

    if console is None:
        # piped or redirected: rich would assume 80 columns and cut cells; the table is meant whole
        console = Console() if Console().is_terminal else Console(width=200)

    def draw(title: str, header: list[str], rows: list[list[str]], text_columns: int) -> None:
        table = Table(title=title)
        for i, name in enumerate(header):
            # fold, never cut with an ellipsis: a narrow terminal still shows every digit
            table.add_column(name, justify="left" if i < text_columns else "right", overflow="fold")
        for row in rows:
            table.add_row(*row)
        console.print(table)

    header, rows = metrics_table(summaries)
    draw("final metrics", header, rows, text_columns=3)
    for line in notes(summaries):
        console.print(line, markup=False, highlight=False)
    for dataset, a_header, a_rows in ablation_tables(summaries):
        draw(f"ablation: {dataset}", a_header, a_rows, text_columns=1)
    console.print(PERCENT_NOTE, markup=False, highlight=False)
