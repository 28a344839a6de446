"""The user documentation stays true to the code: the generated config reference is current, every config
key and section is described, every Parquet column and GraphML attribute is documented with its type, and
the command lines of docs/scaling.md use options the CLI has."""
from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from schemas.config import PipelineConfig

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def load_reference_module():
    spec = importlib.util.spec_from_file_location("make_config_reference", DOCS / "make_config_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def section_tables(markdown: str, heading: str) -> list[list[str]]:
    """Rows (as cell lists) of the tables under `## heading`, up to the next `## `."""
    match = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", markdown, re.S | re.M)
    assert match, f"no section '## {heading}'"
    rows = []
    for line in match.group(1).splitlines():
        if line.startswith("|") and not re.match(r"^\|[-| ]+\|$", line):
            rows.append([c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]])
    return rows[1:] if rows else rows  # drop the header row


def test_configuration_reference_is_current():
    module = load_reference_module()
    current = (DOCS / "configuration.md").read_text(encoding="utf-8")
    assert current == module.render(), "docs/configuration.md is stale: run python docs/make_config_reference.py"


def test_every_config_key_and_section_is_described():
    module = load_reference_module()
    for section_name, section_field in PipelineConfig.model_fields.items():
        assert module.SECTION_INTRO.get(section_name), f"section [{section_name}] has no introduction"
        for key, field in section_field.annotation.model_fields.items():
            assert field.description and field.description.strip(), f"{section_name}.{key} has no description"


def test_reference_lists_every_key_with_its_default():
    text = (DOCS / "configuration.md").read_text(encoding="utf-8")
    defaults = PipelineConfig()
    module = load_reference_module()
    for section_name, section_field in PipelineConfig.model_fields.items():
        rows = {r[0].strip("`"): r for r in section_tables(text, f"[{section_name}]")}
        for key in section_field.annotation.model_fields:
            assert key in rows, f"{section_name}.{key} missing from docs/configuration.md"
            default = module.toml_value(getattr(getattr(defaults, section_name), key))
            assert rows[key][3] == f"`{default}`".replace("|", "\\|")


def test_rerun_column_reflects_the_cache_keys():
    # spot checks of the computed column against what the stages hash
    text = (DOCS / "configuration.md").read_text(encoding="utf-8")
    runs = {r[0].strip("`"): r[5] for r in section_tables(text, "[run]")}
    evaluate = {r[0].strip("`"): r[5] for r in section_tables(text, "[evaluate]")}
    ingest = {r[0].strip("`"): r[5] for r in section_tables(text, "[ingest]")}
    assert runs["executor"].startswith("nothing") and runs["scheduler"].startswith("nothing")
    assert evaluate["radius"] == "evaluate, report"  # the report shows evaluate's metrics
    assert ingest["lidar_points"] == "everything"


def test_stale_reference_is_detected(tmp_path):
    stale = tmp_path / "configuration.md"
    stale.write_text("# out of date\n")
    result = subprocess.run([sys.executable, str(DOCS / "make_config_reference.py"), "--check", "--out", str(stale)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "stale" in result.stderr


@pytest.mark.parametrize("heading, schema_name", [("edges.parquet", "edges_schema"),
                                                  ("frames.parquet", "frames_schema")])
def test_every_parquet_column_is_documented_with_its_type(heading, schema_name):
    import stages.io.formats as formats

    schema: pa.Schema = getattr(formats, schema_name)()
    rows = section_tables((DOCS / "formats.md").read_text(encoding="utf-8"), heading)
    documented = {r[0].strip("`"): r for r in rows}
    assert set(documented) == set(schema.names), f"{heading}: documented {sorted(documented)} vs {schema.names}"
    for field in schema:
        row = documented[field.name]
        assert row[1] == f"`{field.type}`", f"{heading}.{field.name}: documented {row[1]}, schema {field.type}"
        assert len(row[2]) > 10, f"{heading}.{field.name} has no meaning"


def test_every_graphml_attribute_is_documented_with_its_type(tmp_path):
    """Write a graph with every attribute present and compare its GraphML keys to docs/formats.md."""
    from stages.io.formats import edges_schema, frames_schema, write_graphml

    frames = pa.table({"frame": [0, 1], "source": ["a.bin", "b.bin"], "run": [0, 0], "timestamp": [0.0, 0.1],
                       "gt_x": [0.0, 1.0], "gt_y": [0.0, 0.0], "gt_z": [0.0, 0.0], "gt_yaw": [0.0, 0.1]},
                      schema=frames_schema())
    pose = np.eye(4)
    pose[0, 3] = 1.0
    edges = pa.table({"src": [0], "dst": [1], "kind": ["verified"], "feature_distance": [0.1], "score": [0.9],
                      "rmse": [0.2], "inliers": [40], "epoch": [1], "relative_pose": [pose.reshape(16).tolist()],
                      "consistent": [True], "proposed_by": ["both"]},
                     schema=edges_schema())
    path = tmp_path / "g.graphml"
    write_graphml(path, frames, edges)
    written = set(re.findall(r'<key id="[^"]+" for="(node|edge)" attr.name="([^"]+)" attr.type="([^"]+)"',
                             path.read_text()))
    rows = section_tables((DOCS / "formats.md").read_text(encoding="utf-8"), "graph.graphml")
    documented = {(r[0], r[1].strip("`"), r[2].strip("`")) for r in rows}
    assert documented == written


def test_scaling_commands_use_real_cli_options():
    import typer.main

    from pipeline.cli import app

    command = typer.main.get_command(app)
    run_options = {opt for param in command.commands["run"].params for opt in param.opts}
    text = (DOCS / "scaling.md").read_text(encoding="utf-8")
    lines = [line for line in re.findall(r"```\n(.*?)```", text, re.S) for line in line.splitlines()]
    runs = [line for line in lines if line.startswith("tfvpr-pipeline run ")]
    assert runs, "docs/scaling.md shows no tfvpr-pipeline run command"
    for line in runs:
        for option in re.findall(r"(?<!\S)(--[a-z-]+)", line):
            assert option in run_options, f"docs/scaling.md uses {option}, which `run` does not have"
    assert any("dask scheduler" in line for line in lines) and any(
        line.strip().endswith("--nthreads 1 --nworkers N") and "dask worker tcp://HOST:8786" in line
        for line in lines)
