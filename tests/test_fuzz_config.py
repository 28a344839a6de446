"""Fuzzing of what a user types or writes: pipeline.toml content, --set strings and the CLI's run options
through pipeline.config.resolve_config (a valid PipelineConfig or a one-line ConfigError, never another
exception), and the path rules of dataset.toml through open_dataset (inside the dataset or DatasetError).

Examples per parser (hypothesis max_examples): TOML-ish text 300, random text and bytes 200, typed tables
with wrong types and values 300, --set strings 300, run options 200, dataset.toml paths 150.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from pipeline.config import resolve_config
from schemas.errors import ConfigError, DatasetError
from schemas.config import VARIANTS, PipelineConfig


def fuzz(examples: int):
    return settings(max_examples=examples, deadline=None, database=None,  # no .hypothesis/ in the repo
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


SECTIONS = {name: list(field.annotation.model_fields) for name, field in PipelineConfig.model_fields.items()}
ALL_KEYS = sorted({key for keys in SECTIONS.values() for key in keys})
SECTION_NAMES = st.sampled_from(list(SECTIONS) + ["bogus", "Run", "run.train", ""])

# TOML value literals, valid and not: numbers at the edges, wrong types, structures, dates, junk.
VALUE_TEXT = st.one_of(
    st.sampled_from(["1", "-1", "0", "3", "1e400", "-1e400", "nan", "inf", "-inf", "1.5", "0.0", "true", "false",
                     "[1, 2]", "[]", "[[1]]", "{}", "{a = 1}", '"x"', "''", "'''x'''", '"tfvpr"', '"sptm+a"',
                     '"dask"', '"cuda"', '"max"', "1979-05-27", "07:32:00", "1979-05-27T07:32:00Z", "0x10",
                     "1_000", "99999999999999999999999", "[1, \"a\"]", "\"\\u0000\"", "\"a\\nb\"", "=", "[",
                     '"unterminated']),
    st.integers().map(str), st.floats().map(repr), st.text(max_size=12))
LINE = st.one_of(
    st.sampled_from(["[run]", "[train]", "[ingest]", "[net]", "[verify]", "[expand]", "[[run]]", "[run.sub]",
                     "[", "]", "", "# comment", "[dataset]", "run = 1", "train = [1]"]),
    st.builds(lambda key, value: f"{key} = {value}",
              st.sampled_from(ALL_KEYS + ["x", "run.seed", '"q"', "variant", "epochs"]), VALUE_TEXT),
    st.text(max_size=30))
TOML_ISH = st.lists(LINE, max_size=14).map("\n".join)

SCALARS = st.one_of(
    st.integers(min_value=-(2 ** 70), max_value=2 ** 70), st.integers(min_value=-3, max_value=70_000),
    st.floats(allow_nan=True, allow_infinity=True), st.booleans(), st.text(max_size=16),
    st.sampled_from(list(VARIANTS) + ["local", "dask", "auto", "cpu", "cuda", "min", "max", "mean", "median",
                                      "error", "skip", "temporal", "ground_truth", ""]),
    st.dates(), st.datetimes(), st.times())
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.text(max_size=8), inner, max_size=3), max_leaves=8)


@st.composite
def config_tables(draw) -> dict:
    """pipeline.toml shaped data: real sections and keys (sometimes unknown ones) with random values."""
    data: dict = {}
    for section in draw(st.lists(SECTION_NAMES, unique=True, max_size=4)):
        if draw(st.integers(0, 9)) == 0:  # a section that is not a table
            data[section] = draw(SCALARS)
            continue
        keys = SECTIONS.get(section, []) + ["unknown_key", "seed"]
        data[section] = draw(st.dictionaries(st.sampled_from(keys), VALUES, max_size=4))
    return data


def resolves_or_config_error(**kwargs) -> PipelineConfig | None:
    """The property: a valid config, or a ConfigError whose message is one line; nothing else."""
    try:
        conf = resolve_config(**kwargs)
    except ConfigError as exc:
        assert "\n" not in str(exc), str(exc)
        return None
    assert isinstance(conf, PipelineConfig)
    assert PipelineConfig.model_validate(conf.model_dump()) == conf  # and it is valid as a whole
    return conf


@fuzz(300)
@given(text=TOML_ISH)
def test_fuzz_toml_ish_config_files(tmp_path, text):
    path = tmp_path / "pipeline.toml"
    path.write_text(text, encoding="utf-8")
    resolves_or_config_error(config_file=path)


@fuzz(200)
@given(content=st.one_of(st.text(max_size=200), st.binary(max_size=200)))
def test_fuzz_random_text_and_bytes_as_config_file(tmp_path, content):
    path = tmp_path / "pipeline.toml"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    resolves_or_config_error(config_file=path)


@fuzz(300)
@given(data=config_tables())
def test_fuzz_typed_tables_with_wrong_types_and_values(tmp_path, data):
    try:
        text = tomli_w.dumps(data)
    except (TypeError, ValueError):  # not representable in TOML (e.g. a key tomli_w refuses)
        assume(False)
    path = tmp_path / "pipeline.toml"
    path.write_text(text, encoding="utf-8")
    resolves_or_config_error(config_file=path)


def _toml_literal(value) -> str:
    """A value as --set would get it typed: its TOML spelling (or, for tables, something close)."""
    try:
        text = tomli_w.dumps({"v": value})
    except (TypeError, ValueError):
        return repr(value)
    return text.split("=", 1)[1].strip() if text.startswith("v = ") else text


SET_ITEMS = st.one_of(
    st.text(max_size=40),
    st.builds(lambda section, key, raw: f"{section}.{key}={raw}", SECTION_NAMES,
              st.sampled_from(ALL_KEYS + ["nope", "", "a.b"]), VALUE_TEXT),
    st.builds(lambda section, key, value: f"{section}.{key}={_toml_literal(value)}", SECTION_NAMES,
              st.sampled_from(ALL_KEYS), VALUES))


@fuzz(300)
@given(items=st.lists(SET_ITEMS, max_size=4))
def test_fuzz_set_overrides(items):
    resolves_or_config_error(overrides=items)


@fuzz(200)
@given(variant=st.one_of(st.none(), st.sampled_from(VARIANTS), st.text(max_size=10)),
       epochs=st.one_of(st.none(), st.integers(min_value=-5, max_value=50)),
       seed=st.one_of(st.none(), st.integers(min_value=-(2 ** 70), max_value=2 ** 70)),
       executor=st.one_of(st.none(), st.sampled_from(["local", "dask", "Dask", ""]), st.text(max_size=6)),
       scheduler=st.one_of(st.none(), st.text(max_size=20)))
def test_fuzz_run_options(variant, epochs, seed, executor, scheduler):
    conf = resolves_or_config_error(variant=variant, epochs=epochs, seed=seed, executor=executor,
                                    scheduler=scheduler)
    if conf is not None:  # an option that was accepted is the one in effect
        assert variant is None or conf.run.variant == variant
        assert epochs is None or conf.run.epochs == epochs
        assert seed is None or conf.run.seed == seed


def test_known_bad_inputs_are_config_errors(tmp_path):
    """Cases the fuzzers found (or would have): each must be a ConfigError, not a crash."""
    for items in (["run.variant=[1]"], ["run.variant={a = 1}"], ["run.epochs=1e400"], ["train.margin=nan"],
                  ["net.point_widths=[1, \"a\"]"], ["=1"], ["run.=3"], [".seed=3"], ["run.seed.x=1"]):
        with pytest.raises(ConfigError):
            resolve_config(overrides=items)
    path = tmp_path / "bad.toml"
    for text in ("[run]\nvariant = [1]\n", "run = 1\n", "[run]\nseed = 1979-05-27\n", "[[run]]\nseed = 1\n",
                 "\x00", "[train]\nmargin = nan\n"):
        path.write_text(text)
        with pytest.raises(ConfigError):
            resolve_config(config_file=path)
    path.write_bytes(b"\xff\xfe[run]")
    with pytest.raises(ConfigError):
        resolve_config(config_file=path)


# ------------------------------------------------------------------------------------------------
# dataset.toml path rules


@pytest.fixture(scope="module")
def escape_layout(tmp_path_factory) -> Path:
    """root/ with scans/, inside/scans2/, in_link -> inside (allowed), out_link -> ../outside (escape)."""
    base = tmp_path_factory.mktemp("escape")
    root, outside = base / "root", base / "outside"
    for folder in (root / "scans", root / "inside" / "scans2", outside / "scans"):
        folder.mkdir(parents=True)
        for k in range(3):
            np.save(folder / f"{k:03d}.npy", np.zeros((4, 3), np.float32))
    (outside / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3)
    (root / "in_link").symlink_to(root / "inside", target_is_directory=True)
    (root / "out_link").symlink_to(outside, target_is_directory=True)
    (root / "poses_link.txt").symlink_to(outside / "poses.txt")
    return root


def _open_with(root: Path, table: dict):
    from stages.io.dataset import open_dataset

    (root / "dataset.toml").write_text(tomli_w.dumps({"dataset": table}))
    try:
        return open_dataset(root)
    finally:
        (root / "dataset.toml").unlink()


@pytest.mark.parametrize("key, value, needle", [
    ("scans", "../outside/scans", "inside the dataset"),
    ("scans", "scans/../../outside/scans", "inside the dataset"),
    ("scans", "/etc", "inside the dataset"),
    ("scans", "out_link/scans", "outside the dataset"),
    ("poses", "poses_link.txt", "outside the dataset"),
    ("timestamps", "../outside/poses.txt", "inside the dataset"),
    ("scans", "sc\x00ans", "NUL"),
])
def test_dataset_toml_paths_that_escape_are_refused(escape_layout, key, value, needle):
    table = {"modality": "lidar", key: value}
    with pytest.raises(DatasetError, match=needle):
        _open_with(escape_layout, table)


def test_dataset_toml_paths_inside_are_followed(escape_layout):
    assert len(_open_with(escape_layout, {"scans": "in_link/scans2"}).frames) == 3
    assert len(_open_with(escape_layout, {"scans": "./inside/scans2"}).frames) == 3


SEGMENTS = st.sampled_from(["..", ".", "scans", "inside", "scans2", "in_link", "out_link", "outside", "", "~",
                            "poses_link.txt", "000.npy", "\x00", " ", "C:", "\\..", "..."])


@st.composite
def dataset_paths(draw) -> str:
    if draw(st.integers(0, 9)) == 0:
        return draw(st.text(max_size=20))
    prefix = draw(st.sampled_from(["", "", "/", "//", "./"]))
    return prefix + "/".join(draw(st.lists(SEGMENTS, min_size=1, max_size=5)))


@fuzz(150)
@given(key=st.sampled_from(["scans", "poses", "timestamps"]), path=dataset_paths())
def test_fuzz_dataset_toml_paths_stay_inside_or_fail_cleanly(escape_layout, key, path):
    try:
        spec = _open_with(escape_layout, {"modality": "lidar", key: path})
    except DatasetError:
        return
    # accepted: the path named in dataset.toml resolves inside the dataset (symlinks followed)
    assert (escape_layout / path).resolve().is_relative_to(escape_layout.resolve()), path
    if key == "poses":
        assert spec.poses is not None  # and it is the file that was read
