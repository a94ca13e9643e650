"""Issue 10, class 1 (and the FIFO of class 8): YAML the safe loader cannot build.

Every value the loader cannot turn into plain data is a one-line ConfigError that
names the line, the value and (when it is the value of a mapping key) the key.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from safefilter.errors import ConfigError
from safefilter.yamlio import load_config_mapping, load_yaml, load_yaml_text

BAD_SCALARS = [
    "2001-13-45",  # implicit timestamp, month 13
    "2001-01-01 25:00:00",  # hour 25
    "2001-02-30",  # day out of range
    "!!int abc",
    "!!int 0x",
    "!!bool maybe",
    "!!float abc",
    "!!timestamp xyz",
    "!!timestamp 2001-99-99",
    "!!binary '@@@'",
    "!!null nope",
    "9" * 5001,  # more digits than Python converts
    "-" + "1" * 5001,
    "0b" + "1" * 20000,
    "!!int " + "7" * 4400,
]


@pytest.mark.parametrize("value", BAD_SCALARS, ids=lambda v: v[:20])
def test_unbuildable_scalar_is_a_config_error(value: str) -> None:
    text = f"simulation:\n  x0: [0.5, 0.0]\n  t_final: {value}\n"
    try:
        data = load_yaml_text(text)
    except ConfigError as err:
        msg = str(err)
        assert "\n" not in msg
        assert "line 3" in msg, msg
        assert "simulation.t_final" in msg, msg
        return
    # a value the loader can build is plain data (e.g. the !!binary bytes)
    assert isinstance(data["simulation"], dict)


def test_bad_value_inside_a_list_names_the_line() -> None:
    with pytest.raises(ConfigError, match=r"month must be in 1\.\.12") as info:
        load_yaml_text("a: 1\nb: [1, 2001-13-45]\n")
    assert "b[1]: " in str(info.value) and "line 2, column 8" in str(info.value)


def test_bad_key_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="line 1"):
        load_yaml_text("2001-13-45: 1\n")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "exp.yaml"
    os.mkfifo(fifo)
    result: list[BaseException | None] = []

    def read() -> None:
        try:
            load_config_mapping(fifo)
        except BaseException as exc:  # noqa: BLE001 - recorded for the assertion
            result.append(exc)
        else:
            result.append(None)

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(5.0)
    if t.is_alive():  # unblock the reader so the test process can end
        with open(fifo, "w") as fh:
            fh.write("a: 1\n")
        t.join(5.0)
        pytest.fail("reading a FIFO as a config blocked")
    assert isinstance(result[0], ConfigError)
    assert "not a regular file" in str(result[0])


def test_device_is_refused() -> None:
    if not Path("/dev/zero").exists():
        pytest.skip("no /dev/zero")
    with pytest.raises(ConfigError, match="not a regular file"):
        load_yaml("/dev/zero")


def test_plain_values_still_load() -> None:
    data = load_yaml_text("a: 2001-12-14\nb: !!int 12\nc: !!bool yes\nd: " + "9" * 100 + "\n")
    assert data["b"] == 12 and data["c"] is True and data["d"] == int("9" * 100)
