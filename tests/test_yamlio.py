"""Tests of safefilter.yamlio: strict, safe YAML reading."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest

from safefilter import yamlio
from safefilter.errors import ConfigError
from safefilter.yamlio import (
    MAX_ALIASES,
    MAX_YAML_BYTES,
    load_config_mapping,
    load_yaml,
    load_yaml_text,
)


def billion_laughs(levels: int = 9) -> str:
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    names = "abcdefghijklmnop"
    for prev, name in zip(names[: levels - 1], names[1:levels], strict=True):
        lines.append(f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def test_plain_document(tmp_path: Path):
    text = "system:\n  states: [x1, x2]\n  f: [x2, -sin(x1)]\nseed: 3\nrate: 1.5e-3\nok: true\n"
    path = tmp_path / "exp.yaml"
    path.write_text(text)
    expected = {
        "system": {"states": ["x1", "x2"], "f": ["x2", "-sin(x1)"]},
        "seed": 3,
        "rate": 1.5e-3,
        "ok": True,
    }
    assert load_yaml(path) == expected
    assert load_yaml(str(path)) == expected
    assert load_yaml(text, is_text=True) == expected
    assert load_yaml_text(text) == expected
    assert load_config_mapping(path) == expected


def test_small_aliases_and_merge_keys_work():
    data = load_yaml_text("base: &b {x: 1, y: 2}\nd:\n  <<: *b\n  x: 3\nl: &l [1, 2]\nm: *l\n")
    assert data["d"] == {"x": 3, "y": 2}
    assert data["m"] == [1, 2]


def test_billion_laughs_rejected():
    with pytest.raises(ConfigError, match="YAML aliases expand too much"):
        load_yaml_text(billion_laughs())


def test_billion_laughs_file_rejected(tmp_path: Path):
    path = tmp_path / "lol.yaml"
    path.write_text(billion_laughs())
    with pytest.raises(ConfigError, match="YAML aliases expand too much") as info:
        load_config_mapping(path)
    assert info.value.key == str(path)


def test_too_many_aliases_rejected():
    text = "a: &a 1\nb: [" + ", ".join(["*a"] * (MAX_ALIASES + 1)) + "]\n"
    with pytest.raises(ConfigError, match="YAML aliases expand too much"):
        load_yaml_text(text)


def test_recursive_alias_rejected():
    with pytest.raises(ConfigError, match="recursive alias"):
        load_yaml_text("a: &a [1, *a]\n")


def test_duplicate_keys_name_key_and_line():
    with pytest.raises(ConfigError) as info:
        load_yaml_text("a: 1\nb: 2\na: 3\n")
    assert "duplicate key 'a' at line 3" in str(info.value)
    assert "line 1" in str(info.value)
    with pytest.raises(ConfigError, match="duplicate key 'sigma' at line 4"):
        load_yaml_text("trigger:\n  kind: issf\n  sigma: 0.1\n  sigma: 0.2\n")


@pytest.mark.parametrize(
    "text",
    [
        "a: !!python/object/apply:os.system ['touch /tmp/safefilter_pwned']\n",
        "!!python/name:os.system\n",
        "a: !!python/object:collections.OrderedDict {}\n",
        "a: !!python/tuple [1, 2]\n",
        "a: !custom 1\n",
    ],
)
def test_python_and_unknown_tags_rejected(text):
    with pytest.raises(ConfigError, match="could not read YAML: the tag .* is not allowed"):
        load_yaml_text(text)


def test_python_tag_in_file_runs_nothing(tmp_path: Path):
    marker = tmp_path / f"pwned_{uuid.uuid4().hex}"
    path = tmp_path / "evil.yaml"
    path.write_text(f"a: !!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(ConfigError):
        load_yaml(path)
    assert not marker.exists()


def test_bad_syntax_one_line_with_position():
    with pytest.raises(ConfigError) as info:
        load_yaml_text("a: 1\nb: [1, 2\nc: 3\n", where="exp.yaml")
    message = str(info.value)
    assert message.startswith("exp.yaml: could not read YAML: ")
    assert "at line 3, column" in message
    assert "\n" not in message
    with pytest.raises(ConfigError, match=r"at line 2, column 1$"):
        load_yaml_text("a:\n\tb: 1\n")
    with pytest.raises(ConfigError, match="mapping values are not allowed here at line 1"):
        load_yaml_text("a: b: c\n")


def test_non_mapping_top_level(tmp_path: Path):
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must be a mapping .* got list"):
        load_config_mapping(path)
    assert load_yaml(path) == [1, 2]
    with pytest.raises(ConfigError, match="got str"):
        load_config_mapping("just text", is_text=True)
    with pytest.raises(ConfigError, match="empty"):
        load_config_mapping("", is_text=True)
    with pytest.raises(ConfigError, match="keys must be strings"):
        load_config_mapping("1: a\n", is_text=True)


def test_missing_file_and_directory(tmp_path: Path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match=f"file not found: {missing}"):
        load_yaml(missing)
    with pytest.raises(ConfigError, match="not a file"):
        load_yaml(tmp_path)


def test_too_large_document(tmp_path: Path):
    big = "a: '" + "x" * MAX_YAML_BYTES + "'\n"
    with pytest.raises(ConfigError, match="too large"):
        load_yaml_text(big)
    path = tmp_path / "big.yaml"
    path.write_text(big)
    with pytest.raises(ConfigError, match="too large"):
        load_yaml(path)


def test_too_many_nodes_rejected(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(yamlio, "MAX_YAML_NODES", 1000)
    assert len(load_yaml_text("a: [" + ",".join(["1"] * 990) + "]\n")["a"]) == 990
    with pytest.raises(ConfigError, match="more than 1000 nodes"):
        load_yaml_text("a: [" + ",".join(["1"] * 1001) + "]\n")


def test_deep_nesting_rejected():
    with pytest.raises(ConfigError, match="could not read YAML"):
        load_yaml_text("a: " + "[" * 3000 + "]" * 3000 + "\n")


def test_non_string_text_rejected():
    with pytest.raises(ConfigError, match="got bytes"):
        load_yaml_text(b"a: 1")  # type: ignore[arg-type]
